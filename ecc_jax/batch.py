"""``ej.align_batch``: :func:`ecc_jax.align` over a leading batch axis, compiled once per
static configuration, in chunks whose size suits the platform."""

from __future__ import annotations

from functools import partial

import equinox as eqx
import jax
import numpy as np

from .align import DEFAULTS, align
from .checks import check_int, check_nonnegative, check_static
from .chunking import default_chunk, map_in_chunks, pairs_at_a_time
from .methods import get_method
from .results import Alignment
from .sampling import as_numeric, host_input

__all__ = ["align_batch"]


def align_batch(
    templates,
    images,
    *,
    init=None,
    template_mask=None,
    image_mask=None,
    batch_size: int | None = None,
    **options,
) -> Alignment:
    """:func:`align` over a leading batch axis, with shared options.

    ``templates`` (B, Ht, Wt[, C]) and ``images`` (B, H, W[, C]) are batched (or one
    template (Ht, Wt[, C]) is shared by every pair: its pyramid and prefilters are then
    computed once per chunk, not once per pair, as for a stack's reference); ``init``
    (B, 3, 3) or (3, 3), and the masks (B, h, w) or (h, w), are batched when they carry
    the extra leading axis and shared otherwise.

    ``batch_size`` pairs at a time are aligned together by ``jax.vmap``; chunks follow
    one another (``jax.lax.map``). The default is that of :mod:`ecc_jax.chunking`, which
    a ``jax.vmap`` of :func:`align` keeps to as well: the whole batch on an accelerator. On
    the CPU it is 16 where the method's step is one pass of the compiled kernel
    (``fa-ecc``, ``ic-ecc``, ``fa-lk`` and ``sic`` with bilinear sampling,
    :mod:`ecc_jax.gram`): a chunk's
    pairs then share one kernel call per iteration, and a pair that has stopped costs
    next to nothing. Otherwise it is 1: pairs aligned one after another stay in cache
    and each stops after its own iterations. (benchmarks/RESULTS.md has the timings
    behind both choices.) The results agree up to floating-point rounding.

    numpy inputs cross to the device as :func:`align`'s do (:mod:`ecc_jax.sampling.host`):
    copied once into a buffer JAX takes as it is, in their own dtype (uint8 stays uint8,
    cast in the compiled call), so later writes to them never change the result.

    Compiled once per static configuration and shapes: a call with new images, init,
    masks, ``tol`` or ``rho_tol`` of the same shapes reuses the compiled program.

    Args:
        templates: (B, Ht, Wt) or (B, Ht, Wt, C) templates, or one template of the
            images' rank less one, shared.
        images: (B, H, W) or (B, H, W, C) images, same rank and batch size.
        init: None, ``"search"``, a (3, 3) / (2, 3) warp shared by all pairs, or
            (B, 3, 3) / (B, 2, 3) warps, one per pair (as :func:`align`'s ``init``).
        template_mask: None, one (Ht, Wt) mask, or (B, Ht, Wt) masks.
        image_mask: None, one (H, W) mask, or (B, H, W) masks.
        batch_size: pairs aligned together by ``jax.vmap`` (>= 1; default above).
        **options: the other keyword options of :func:`align` (``motion``, ``method``,
            ``max_iters``, ``tol``, ...), shared by all pairs.

    Returns:
        An :class:`Alignment` whose fields have a leading axis B.

    Raises:
        TypeError: as :func:`align`.
        ValueError: for templates and images that are not batches of equal rank and
            size, a bad ``batch_size``, or as :func:`align`.

    Examples:
        >>> from ecc_jax.synthetic import shaky_stack
        >>> frames, true = shaky_stack(3)  # (3, 64, 64): frame i = frame 0 seen through true[i]
        >>> res = ej.align_batch(np.broadcast_to(frames[0], frames.shape), frames)
        >>> res.warp.shape, res.params.shape
        ((3, 3, 3), (3, 6))
        >>> errors = ej.corner_error(np.asarray(res.warp), true, (64, 64))  # px
        >>> print(res.status, bool(np.all(errors < 0.5)))
        [0 0 0] True
    """
    templates = host_input(as_numeric(templates, "templates"))
    images = host_input(as_numeric(images, "images"))
    one_template = templates.ndim == images.ndim - 1
    if images.ndim not in (3, 4) or not (one_template or images.ndim == templates.ndim):
        raise ValueError(
            "templates and images must be batches (B, H, W) or (B, H, W, C) of equal rank "
            f"(or one template, of one rank less), got shapes {templates.shape} and "
            f"{images.shape}"
        )
    B = images.shape[0]
    if not one_template and templates.shape[0] != B:
        raise ValueError(
            f"templates and images must have the same batch size, got {templates.shape[0]} and {B}"
        )
    if batch_size is None:
        batch_size = _default_batch_size(B, options)
    batch_size = check_int(batch_size, "batch_size", minimum=1)
    per_pair = {"image": images}
    shared = _shared_options(options)
    (shared if one_template else per_pair)["template"] = templates
    maybe_batched = {"init": init, "template_mask": template_mask, "image_mask": image_mask}
    for name, value in maybe_batched.items():
        if value is None or isinstance(value, str):
            shared[name] = value
            continue
        value = host_input(value)  # a caller's array: never aliased (sampling.host)
        (per_pair if value.ndim == 3 else shared)[name] = value
    arrays, static = eqx.partition(shared, eqx.is_array)
    leaves, treedef = jax.tree.flatten(static)  # hashable: _shared_options checked the leaves
    return _align_batch(per_pair, arrays, (treedef, tuple(leaves)), batch_size)


@partial(jax.jit, static_argnames=("static", "batch_size"))
def _align_batch(per_pair: dict, arrays: dict, static: tuple, batch_size: int) -> Alignment:
    """:func:`align` of each pair of ``per_pair`` (leading axis B) with the shared options
    ``arrays`` (their array leaves, traced) and ``static`` (the rest, flattened: its
    treedef and leaves).

    Compiled once per static configuration: the array leaves are traced; ``static``,
    ``batch_size`` and which of init and the masks are batched are the cache key (a plain
    ``jax.jit``: its dispatch costs less than ``eqx.filter_jit``'s). (Outside a jit, a
    ``lax.map`` of a fresh closure is traced and compiled again at every call.)
    """
    shared = eqx.combine(arrays, jax.tree.unflatten(*static))

    def run(pair):
        return align(**pair, **shared)

    with pairs_at_a_time(batch_size):  # a chunk's vmap then keeps to it (chunking.py)
        return map_in_chunks(run, per_pair, batch_size)


def _shared_options(options: dict) -> dict:
    """``align_batch``'s shared options, checked for :func:`_align_batch`'s cache key.

    ``tol`` and ``rho_tol`` are validated and made arrays: traced, so a new value does
    not compile again. Every other option's non-array leaves must be hashable.
    """
    options = dict(options)
    for name in ("tol", "rho_tol"):
        if options.get(name) is not None:
            value = check_nonnegative(options[name], name, concrete=False)
            # a numpy scalar array: traced like a JAX one, without an eager transfer
            options[name] = value if isinstance(value, jax.Array) else np.asarray(value)
    for name, value in options.items():
        check_static(value, name, traced_arrays=True)
    return options


def _default_batch_size(B: int, options: dict) -> int:
    """``align_batch``'s default ``batch_size``: a ``vmap``'s chunk (:mod:`ecc_jax.chunking`)."""
    try:
        method = get_method(options.get("method", DEFAULTS["method"]), options.get("solver"))
    except (TypeError, ValueError):
        return 1  # align raises the error, naming the argument
    chunk = default_chunk(method, options.get("interpolation", DEFAULTS["interpolation"]))
    return B if chunk is None else chunk
