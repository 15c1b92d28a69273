"""Argument checks shared by :func:`ecc_jax.align`, :func:`ecc_jax.align_stack` and the CLI.

Each check runs in Python, before anything is traced, and raises a ``ValueError`` or
``TypeError`` that names the argument and says what it accepts; each returns the
value in the form the caller uses.
"""

from __future__ import annotations

import jax
import numpy as np

from .sampling import as_warp, cast

__all__ = [
    "SEARCH",
    "check_bool",
    "check_choice",
    "check_init",
    "check_int",
    "check_nonnegative",
]

SEARCH = "search"  # init="search": seed with the global translation search


def check_choice(value, name: str, choices) -> str:
    """``value`` if it is one of ``choices`` (strings)."""
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name} must be one of {sorted(choices)}, got {value!r}")
    return value


def check_int(value, name: str, minimum: int = 0) -> int:
    """``value`` as an int, if it is an integer (not a bool) of at least ``minimum``."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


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
