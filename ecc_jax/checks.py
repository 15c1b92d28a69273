"""Argument checks shared by :func:`ecc_jax.align`, :func:`ecc_jax.align_stack` and the CLI.

Each check runs in Python, before anything is traced, and raises a ``ValueError`` or
``TypeError`` that names the argument and says what it accepts; each returns the
value in the form the caller uses.
"""

from __future__ import annotations

import equinox as eqx
import jax
import numpy as np

from .coarse_to_fine import COARSE_BLUR_SIGMA, FINEST_STAGES, auto_levels
from .sampling import as_mask, as_warp, cast

__all__ = [
    "AUTO",
    "SEARCH",
    "check_blur_sigma",
    "check_bool",
    "check_choice",
    "check_init",
    "check_int",
    "check_levels",
    "check_mask",
    "check_max_iters",
    "check_nonnegative",
    "check_relaxation",
    "check_static",
]

AUTO = "auto"  # levels="auto", blur_sigma="auto": chosen from the template (coarse_to_fine)
SEARCH = "search"  # init="search": seed with the global translation search


def check_choice(value, name: str, choices) -> str:
    """``value`` if it is one of ``choices`` (strings)."""
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name} must be one of {sorted(choices)}, got {value!r}")
    return value


def check_int(value, name: str, minimum: int = 0) -> int:
    """``value`` as an int, if it is an integer (not a bool) of at least ``minimum``."""
    integer = isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)
    if not integer or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_grid(grid) -> tuple[int, int]:
    """``grid`` as a pair (gy, gx) of integers >= 1 (ValueError naming it)."""
    try:
        gy, gx = (check_int(g, "grid", 1) for g in grid)
    except (TypeError, ValueError):
        raise ValueError(f"grid must be a pair (gy, gx) of integers >= 1, got {grid!r}") from None
    return gy, gx


def check_bool(value, name: str) -> bool:
    """``value`` as a bool, if it is one."""
    if not isinstance(value, bool | np.bool_):
        raise TypeError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def check_nonnegative(value, name: str, concrete: bool = True):
    """``value`` as a float >= 0; a tracer passes unchecked unless ``concrete``."""
    if isinstance(value, jax.core.Tracer) and not concrete:
        return value
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a non-negative number, got {value!r}") from None
    if not number >= 0:
        raise ValueError(f"{name} must be a non-negative number, got {value!r}")
    return number


def check_init(init, dtype=np.float64):
    """``init`` as :func:`ecc_jax.align` takes it: None, ``"search"``, or a 3x3 warp of ``dtype``.

    A 2x3 matrix becomes 3x3; a host matrix stays on the host. (Finiteness is not
    checked: a non-finite init is a per-pair status.)
    """
    if init is None:
        return None
    if isinstance(init, str):
        if init == SEARCH:
            return init
        raise ValueError(f"init must be None, 'search' or a 3x3 / 2x3 warp matrix, got {init!r}")
    return cast(as_warp(init, "init"), dtype)


def check_levels(levels, template_shape: tuple[int, int]) -> int:
    """The number of pyramid levels: ``"auto"`` (:func:`~ecc_jax.coarse_to_fine.auto_levels`)
    or an integer >= 1 that keeps the coarsest template at least 4 pixels a side."""
    if isinstance(levels, str) and levels == AUTO:
        return auto_levels(template_shape)
    levels = check_int(levels, "levels", minimum=1)
    coarsest = min(template_shape) / 2 ** (levels - 1)
    if coarsest < 4:
        raise ValueError(
            f"levels={levels} is too many for a {template_shape[0]}x{template_shape[1]} template: "
            "the coarsest level must keep at least 4 pixels a side"
        )
    return levels


def check_blur_sigma(blur_sigma, levels: int) -> tuple[tuple[float, ...], ...]:
    """The prefilters (px) of every level's stages, coarse first: ``"auto"``
    (``COARSE_BLUR_SIGMA`` on the coarse levels; on the finest, ``FINEST_STAGES``, see
    :mod:`ecc_jax.prefilter`) or one non-negative number for all (one stage each)."""
    if isinstance(blur_sigma, str) and blur_sigma == AUTO:
        return ((COARSE_BLUR_SIGMA,),) * (levels - 1) + (FINEST_STAGES,)
    return ((check_nonnegative(blur_sigma, "blur_sigma"),),) * levels


def check_max_iters(max_iters, levels: int) -> tuple[int, ...]:
    """The iteration budget of every level, coarse first, from one integer or one per level."""
    if isinstance(max_iters, tuple | list):
        if len(max_iters) != levels:
            raise ValueError(
                f"max_iters must be an integer or a tuple of {levels} integers (one per level), "
                f"got {max_iters!r}"
            )
        return tuple(check_int(m, "max_iters", minimum=0) for m in max_iters)
    return (check_int(max_iters, "max_iters", minimum=0),) * levels


def check_relaxation(relaxation, blur_sigma: tuple[tuple[float, ...], ...]) -> bool:
    """``relaxation`` as a bool: True, False, or ``"auto"``, on except for the paper's
    algorithm exactly (one level, no prefilter: ``blur_sigma`` as :func:`check_blur_sigma`
    returns it), whose steps the paper's protocol measures unrelaxed."""
    if isinstance(relaxation, str) and relaxation == AUTO:
        return blur_sigma != ((0.0,),)
    if not isinstance(relaxation, bool | np.bool_):
        raise ValueError(f"relaxation must be 'auto', True or False, got {relaxation!r}")
    return bool(relaxation)


def check_mask(mask, shape: tuple[int, int], name: str):
    """None, or the mask as booleans of ``shape`` (checked before a pyramid coarsens it)."""
    return None if mask is None else as_mask(mask, shape, name)


def check_static(value, name: str, traced_arrays: bool = False):
    """``value`` if it can key a compiled program's cache: hashable, or with
    ``traced_arrays`` (its array leaves are traced) hashable but for its arrays."""
    key = value
    if traced_arrays:
        key = tuple(jax.tree.leaves(eqx.filter(value, eqx.is_array, inverse=True)))
    try:
        hash(key)
    except TypeError:
        kind = "an array or a hashable" if traced_arrays else "a hashable"
        raise TypeError(f"{name} must be {kind} (static) value, got {value!r}") from None
    return value
