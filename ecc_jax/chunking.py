"""How a ``jax.vmap`` of the alignment runs: a chunk of pairs at a time.

``jax.vmap(ej.align)`` and :func:`ecc_jax.align_batch` batch the same compiled core. How
many pairs run side by side matters on the CPU: a batch of B pairs, all at once, holds B
of every per-pair intermediate (the images cast to float, their prefiltered and masked
copies), which at B = 256 and 512x512 is hundreds of MB of fresh memory per call, and no
cache keeps it. A chunk at a time, the chunk's intermediates are reused from one chunk to
the next (benchmarks/RESULTS.md, issue 30: for 256 pairs of the paper's workload, all at
once took 0.69 ms per pair in float32 and 1.18 in uint8, chunks of 16 0.38 and 0.47).

So the alignment's solve (:func:`chunked_vmap`) carries its own batching rule: under
``vmap`` it runs ``chunk`` pairs at a time (``jax.lax.map``), each chunk vectorised. The
chunk (:func:`vmap_chunk`) is :func:`ecc_jax.align_batch`'s ``batch_size`` inside it, and
by default:

* on an accelerator, the whole batch (None);
* on the CPU, 16 where the method's step is one pass of the compiled kernel (FA-ECC,
  IC-ECC, FA-LK and SIC with bilinear sampling, :mod:`ecc_jax.gram`): a chunk's pairs share
  one kernel call per iteration, and a stopped pair costs next to nothing;
* otherwise 1: pairs one after another stay in cache, each stopping after its own
  iterations.

The results agree with an unchunked ``vmap`` up to floating-point rounding. The rule
applies where no derivative flows into the solve, which is what the implicit adjoint
ensures; with ``adjoint="unrolled"`` the iterations are differentiated, and ``vmap``
batches them all at once.
"""

from __future__ import annotations

import contextlib
import contextvars
from collections.abc import Callable, Iterator

import equinox as eqx
import jax
import jax.numpy as jnp

from .gram import kernel_available
from .methods import AbstractMethod

__all__ = [
    "CPU_KERNEL_CHUNK",
    "chunked_vmap",
    "default_chunk",
    "map_in_chunks",
    "pairs_at_a_time",
    "vmap_chunk",
]

CPU_KERNEL_CHUNK = 16  # pairs a chunk on the CPU where the compiled kernel makes each step

# align_batch's batch_size, while align_batch traces its pairs (None: the defaults)
_BATCH_SIZE: contextvars.ContextVar[int | None] = contextvars.ContextVar("batch_size", default=None)


@contextlib.contextmanager
def pairs_at_a_time(batch_size: int) -> Iterator[None]:
    """Within it, a ``vmap`` of :func:`ecc_jax.align` runs ``batch_size`` pairs at a time
    (:func:`ecc_jax.align_batch`'s ``batch_size``)."""
    token = _BATCH_SIZE.set(batch_size)
    try:
        yield
    finally:
        _BATCH_SIZE.reset(token)


def default_chunk(method: AbstractMethod, interpolation: str) -> int | None:
    """The default pairs a chunk for this method and interpolation on this platform (the
    module docstring's rules); None: all at once."""
    if jax.default_backend() != "cpu":
        return None
    kernel = method.gram_step and interpolation == "linear" and kernel_available()
    return CPU_KERNEL_CHUNK if kernel else 1


def vmap_chunk(method: AbstractMethod, interpolation: str, adjoint: str) -> int | None:
    """The pairs a chunk of a ``vmap`` of this alignment: :func:`pairs_at_a_time`'s, else
    :func:`default_chunk`; None (all at once) with ``adjoint="unrolled"``. Read when
    :func:`ecc_jax.align` is traced, so part of its static configuration."""
    if adjoint == "unrolled":
        return None
    given = _BATCH_SIZE.get()
    return default_chunk(method, interpolation) if given is None else given


def map_in_chunks(fn: Callable, xs, chunk: int | None):
    """``jax.vmap(fn)(xs)`` (``xs`` a pytree of arrays with a leading axis of B pairs), at
    most ``chunk`` at a time: chunks follow one another (``jax.lax.map``), each vectorised.

    The B pairs go in the fewest chunks of at most ``chunk``, all of one size (B = 60 at
    16: four of 15); where B is not a multiple of it, the last chunk ends at pair B and
    overlaps the one before it (B = 50: 13, 13, 13 and pairs 37-49), whose results for
    those pairs are dropped. jax.lax.map's own remainder slices the other pairs off first,
    which XLA:CPU copies whole (60 frames of 256x256 in chunks of 16 took 1.2x as long).
    Each array enters the loop flattened, (B, -1), and takes its shape back inside: with
    its own shape XLA:CPU copied a (B, H, W, 1) image stack whole into the loop first (a
    copy of every input, 0.35 ms per pair of the paper's workload)."""
    leaves, treedef = jax.tree.flatten(xs)
    pairs = leaves[0].shape[0]
    if chunk is None or chunk >= pairs:
        return jax.vmap(fn)(xs)
    count = -(-pairs // chunk)
    size = -(-pairs // count)
    shapes = [x.shape[1:] for x in leaves]
    flat = [x.reshape(pairs, -1) for x in leaves]

    def one(pair_leaves):
        shaped = [x.reshape(s) for x, s in zip(pair_leaves, shapes, strict=True)]
        return fn(jax.tree.unflatten(treedef, shaped))

    if pairs % size == 0:  # equal chunks without an overlap
        return jax.lax.map(one, flat, batch_size=None if size == 1 else size)

    def chunk_at(start):
        return jax.vmap(one)([jax.lax.dynamic_slice_in_dim(x, start, size) for x in flat])

    ys = jax.lax.map(chunk_at, jnp.minimum(jnp.arange(count) * size, pairs - size))

    def in_order(y):  # (count, size, ...) -> (pairs, ...), the overlap's repeats dropped
        y = y.reshape(count * size, *y.shape[2:])
        return jnp.concatenate([y[: pairs - size], y[-size:]])

    return jax.tree.map(in_order, ys)


def chunked_vmap(fn: Callable, chunk: int | None) -> Callable:
    """``fn`` of one pytree argument, whose ``vmap`` runs ``chunk`` pairs at a time.

    The unbatched leaves of the argument (a template shared by every pair, say) stay
    unbatched: each chunk reads them as they are. Every output leaf is batched. Not for a
    function that is differentiated (``jax.custom_batching.custom_vmap`` has no reverse
    mode): :func:`ecc_jax.align` wraps its solve, inside the implicit adjoint.
    """
    if chunk is None:
        return fn
    batched_fn = jax.custom_batching.custom_vmap(fn)

    @batched_fn.def_vmap
    def rule(axis_size: int, in_batched: list, x):
        batched, shared = eqx.partition(x, in_batched[0])

        def one(pairs):
            return fn(eqx.combine(pairs, shared))

        out = map_in_chunks(one, batched, chunk)
        return out, jax.tree.map(lambda _: True, out)

    return batched_fn
