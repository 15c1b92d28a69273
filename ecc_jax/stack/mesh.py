"""The device mesh of a stack run, and the sharded calls that run on it.

A chunk of frames is padded to one fixed length (one compiled program for the whole stack)
and split over a 1-D :class:`jax.sharding.Mesh` of devices (axis ``"batch"``), where every
device runs :func:`ecc_jax.align_batch` on its share under :func:`jax.shard_map`: one CPU,
several GPUs, or several hosts under :func:`jax.distributed.initialize` run the same code.
Every process holds the host arrays in full; results are gathered back to every process.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from ..batch import align_batch
from ..sampling import aligned_empty, float_dtype, is_aligned, transfer_dtype, warp_image

AXIS = "batch"  # the mesh axis the frames of a chunk are split over


class Mesh:
    """A 1-D mesh of ``devices`` over the frames of a chunk, padded to ``length`` rows (the
    chunk size rounded up to a multiple of the device count)."""

    def __init__(self, devices, batch_size: int):
        devices = list(jax.devices() if devices is None else devices)
        if not devices:
            raise ValueError("devices must hold at least one device")
        self.mesh = jax.sharding.Mesh(np.array(devices), (AXIS,))
        self.length = -(-batch_size // len(devices)) * len(devices)

    def rows(self, x: np.ndarray, dtype=None, fill=0) -> jax.Array:
        """``x`` (b, ...) padded with ``fill`` to ``length`` rows and split over the devices, in
        ``dtype`` (default: its own, as :func:`~ecc_jax.sampling.host.transfer_dtype`;
        frames stay uint8 and are cast in the compiled call). A chunk that JAX can take
        as it is (aligned, full, of that dtype) is not copied; it is only read while
        :func:`ecc_jax.align_stack` waits for its results."""
        dtype = transfer_dtype(x.dtype if dtype is None else dtype)
        if len(x) == self.length and x.dtype == dtype and is_aligned(x):
            return _put(x, NamedSharding(self.mesh, P(AXIS)))
        padded = aligned_empty((self.length, *x.shape[1:]), dtype)
        padded[: len(x)] = x
        padded[len(x) :] = fill
        return _put(padded, NamedSharding(self.mesh, P(AXIS)))

    def replicated(self, x: np.ndarray) -> jax.Array:
        return _put(
            np.asarray(x, jax.dtypes.canonicalize_dtype(x.dtype)), NamedSharding(self.mesh, P())
        )

    def gather(self, arrays, n: int) -> list[np.ndarray]:
        """The first ``n`` rows of each sharded array, on the host (from every process)."""
        return [np.asarray(a)[:n] for a in multihost_utils.process_allgather(arrays, tiled=True)]

    def warp(self, frames, warps, shape, interpolation: str, fill) -> np.ndarray:
        aligned = _warp_rows(
            self.rows(frames),
            self.rows(warps, float_dtype(frames.dtype)),
            fill,
            shape=shape,
            interpolation=interpolation,
        )
        return self.gather([aligned], len(frames))[0]


def _put(x: np.ndarray, sharding: NamedSharding) -> jax.Array:
    """A global array from a host array every process holds in full."""
    return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])


@partial(jax.jit, static_argnames=("mesh", "options"))
def align_sharded(template, frames, inits, masks, *, mesh: jax.sharding.Mesh, options: tuple):
    """Align each frame (rows split over ``mesh``) to ``template`` with ``align_batch``,
    each device its own rows (on the CPU one pair after another). Returns the warps,
    rho, status, iterations and corner_std (NaN without ``uncertainty=True``), split like
    the frames."""

    def per_device(template, frames, inits, masks):
        kwargs = {"init": inits, **dict(options), **masks}
        res = align_batch(template, frames, **kwargs)  # one template, shared
        corner_std = res.corner_std
        if corner_std is None:  # without uncertainty=True
            corner_std = jnp.full((frames.shape[0], 4), jnp.nan, res.rho.dtype)
        return res.warp, res.rho, res.status, res.iterations, corner_std

    rows = P(AXIS)
    return jax.shard_map(
        per_device,
        mesh=mesh,
        in_specs=(P(), rows, rows, P()),
        out_specs=rows,
        check_vma=False,  # align's loop carries start replicated and become per-device
    )(template, frames, inits, masks)


@partial(jax.jit, static_argnames=("shape", "interpolation"))
def _warp_rows(frames, warps, fill, *, shape, interpolation):
    """:func:`ecc_jax.warp_image` of every frame with its warp (split like the frames)."""
    one = partial(warp_image, shape=shape, interpolation=interpolation, fill=fill)
    return jax.vmap(one)(frames, warps)
