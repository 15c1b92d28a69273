"""The alignment methods: one final :class:`AbstractMethod` class each, named in :data:`METHODS`.

* :mod:`~ecc_jax.methods.base`: the contract and the pieces every step shares;
* :mod:`~ecc_jax.methods.ecc`: FA-ECC and IC-ECC, the paper's closed-form step;
* :mod:`~ecc_jax.methods.lk`: FA-LK and SIC, the Lucas-Kanade rivals;
* :mod:`~ecc_jax.methods.least_squares`: eq. (3) for any optimistix solver.

A new method is a final subclass of :class:`AbstractMethod` (in a module of its own
here, or in research code): ``ej.align(..., method=MyMethod())`` runs it with the
statuses, the pyramid, ``vmap`` and implicit gradients of every method.
"""

from __future__ import annotations

from .base import AbstractMethod, Config, StepOutput
from .ecc import AbstractForwardAdditive, FaEcc, IcEcc
from .least_squares import Optimistix
from .lk import FaLk, Sic

__all__ = [
    "METHODS",
    "AbstractForwardAdditive",
    "AbstractMethod",
    "Config",
    "FaEcc",
    "FaLk",
    "IcEcc",
    "Optimistix",
    "Sic",
    "StepOutput",
    "get_method",
]

METHODS: dict[str, AbstractMethod] = {
    "fa-ecc": FaEcc(),
    "ic-ecc": IcEcc(),
    "fa-lk": FaLk(),
    "sic": Sic(),
    "optimistix": Optimistix(),
}
"""The methods by the names ``ej.align(method=...)`` takes: an instance of each.

Examples:
    >>> sorted(ej.METHODS)
    ['fa-ecc', 'fa-lk', 'ic-ecc', 'optimistix', 'sic']
    >>> ej.METHODS["ic-ecc"].template_gradients  # IC-ECC differentiates the template
    True
"""


def get_method(method: str | AbstractMethod, solver=None) -> AbstractMethod:
    """The method ``method`` names (or is), with ``solver`` for ``"optimistix"``.

    Raises ValueError for an unknown name or a solver given to another method, and
    TypeError for a solver that is not an optimistix least-squares solver.
    """
    if isinstance(method, AbstractMethod):
        if solver is not None:
            raise ValueError("solver is only used with method='optimistix'; got a method instance")
        return method
    if not isinstance(method, str) or method not in METHODS:
        raise ValueError(
            f"method must be one of {sorted(METHODS)} or an ecc_jax.AbstractMethod instance, "
            f"got {method!r}"
        )
    if method == "optimistix":
        return Optimistix(solver)
    if solver is not None:
        raise ValueError(f"solver is only used with method='optimistix'; got method={method!r}")
    return METHODS[method]
