"""The align options of a stack run, checked, and their JSON description for the settings.

:func:`ecc_jax.align_stack` passes ``align``'s keywords on to every frame; they become a
static argument of one compiled program, so they are checked and made hashable here, and
recorded (arrays by shape and digest) in the settings line of the CSV that a resumed run
must match.
"""

from __future__ import annotations

import hashlib

import jax
import numpy as np

from ..align import DEFAULTS
from ..checks import check_static

# align's keywords that align_stack passes on, with their defaults (init and motion are its
# own; history is not kept)
ALIGN_OPTIONS = {
    **{k: v for k, v in DEFAULTS.items() if k not in ("motion", "history")},
    "template_mask": None,
    "image_mask": None,
    "solver": None,
}
MASKS = ("template_mask", "image_mask")


def align_options(motion, kwargs: dict) -> dict:
    """Every align option of the run (the defaults made explicit, so a run has one key),
    with ``motion``; masks given as None are left out. TypeError for an unknown keyword or
    an unhashable value, ValueError for a mask that is not one 2-D (h, w) array."""
    unknown = sorted(set(kwargs) - set(ALIGN_OPTIONS))
    if unknown:
        raise TypeError(
            f"align_stack got unexpected keyword arguments {unknown}; "
            f"the align options it passes on are {sorted(ALIGN_OPTIONS)}"
        )
    options = {**ALIGN_OPTIONS, **kwargs, "motion": motion}
    options = {k: v for k, v in options.items() if not (k in MASKS and v is None)}
    if isinstance(options.get("max_iters"), list):
        options["max_iters"] = tuple(options["max_iters"])
    for name in MASKS:
        if name in options and np.ndim(options[name]) != 2:
            raise ValueError(
                f"{name} must be one 2-D mask shared by all frames, got shape "
                f"{np.shape(options[name])}"
            )
    # align_batch checks its options too, but only once traced: a jit's static argument
    # must hash before that.
    for name, value in options.items():
        if name not in MASKS:
            check_static(value, name)
    return options


def non_rigid_options(value, name: str, defaults: dict) -> dict:
    """``align_stack``'s ``patches`` / ``freeform`` (``name``): a grid (gy, gx), ``"GYxGX"``
    or a dict of options, as a dict of every option (``defaults`` for those not given).
    ValueError for a malformed string or an unknown key, naming them."""
    if isinstance(value, str):
        try:
            value = tuple(int(v) for v in value.lower().split("x"))
        except ValueError:
            raise ValueError(f"{name} must look like '4x4', got {value!r}") from None
    if not isinstance(value, dict):
        value = {"grid": value}
    unknown = sorted(set(value) - set(defaults))
    if unknown:
        raise ValueError(f"{name} takes the keys {sorted(defaults)}, got {unknown}")
    return {**defaults, **value}


def digest(x) -> str:
    """16 hex digits of the SHA-1 of an array's dtype, shape and bytes."""
    x = np.ascontiguousarray(x)
    data = f"{x.dtype}{x.shape}".encode() + x.tobytes()
    return hashlib.sha1(data, usedforsecurity=False).hexdigest()[:16]


def describe(value):
    """A JSON value standing for an option: arrays by shape and digest, others by value."""
    if value is None or isinstance(value, str | bool | int | float):
        return value
    if isinstance(value, np.ndarray | jax.Array | np.generic):
        array = np.asarray(value)
        if array.ndim == 0:
            return array.item()
        return {"shape": list(array.shape), "sha1": digest(array)}
    if isinstance(value, tuple | list):
        return [describe(v) for v in value]
    return repr(value)
