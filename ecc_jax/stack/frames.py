"""The frames of a stack, validated once and read chunk by chunk.

A stack is anything with ``shape`` (N, H, W[, C]), ``dtype`` and slicing (an array, a
numpy memmap, a :class:`ecc_jax.io.LazyStack`), a list of equal-shape images, or a path
(opened by :func:`ecc_jax.io.open_stack`). Only ``frames[i:j]`` is ever read.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence

import numpy as np

from ..io import open_stack


class Frames:
    """A validated stack: ``n`` frames of ``frame_shape`` (H, W[, C]), read by chunks."""

    def __init__(self, frames):
        if isinstance(frames, str | os.PathLike):
            frames = open_stack(frames)
        elif not hasattr(frames, "shape"):
            frames = _stack_sequence(frames)
        shape = tuple(int(s) for s in frames.shape)
        if len(shape) not in (3, 4) or (len(shape) == 4 and shape[-1] < 1):
            raise ValueError(f"frames must be a stack (N, H, W) or (N, H, W, C), got shape {shape}")
        if shape[0] == 0:
            raise ValueError("frames is empty: there is nothing to align")
        self.dtype = np.dtype(frames.dtype)
        if self.dtype.kind not in "buif":
            raise TypeError(f"frames must be boolean or real numbers, got dtype {self.dtype}")
        self.source, self.n, self.frame_shape = frames, shape[0], shape[1:]

    def read(self, start: int, stop: int) -> np.ndarray:
        """Frames start..stop-1 as one array (stop - start, H, W[, C])."""
        chunk = np.asarray(self.source[start:stop])
        if chunk.shape != (stop - start, *self.frame_shape):
            raise ValueError(
                f"frames[{start}:{stop}] has shape {chunk.shape}, expected "
                f"{(stop - start, *self.frame_shape)}"
            )
        return chunk

    def chunk_size(self, batch_size: int) -> int:
        """The frames per chunk for chunks of at most ``batch_size``: the fewest chunks, cut
        as equal as they go (100 frames at 64 go as two of 50, not 64 and 36), so the
        padding of the last chunk (which costs as much as a frame) stays below one frame
        per chunk."""
        count = -(-self.n // batch_size)
        return -(-self.n // count)

    def chunks(self, start: int, batch_size: int) -> Iterator[tuple[int, int]]:
        """(start, stop) of each chunk from ``start`` on; chunks begin at multiples of
        ``batch_size``, so a resumed run cuts the stack where an uninterrupted one does."""
        for i in range(start, self.n, batch_size):
            yield i, min(i + batch_size, self.n)


def _stack_sequence(frames) -> np.ndarray:
    """A list or tuple of equally shaped images as one array; the odd one out is named."""
    if not isinstance(frames, Sequence) or isinstance(frames, str | bytes):
        raise TypeError(f"frames must be an array-like stack or a path, got {type(frames)}")
    arrays = [np.asarray(f) for f in frames]
    for k, a in enumerate(arrays):
        if a.shape != arrays[0].shape:
            raise ValueError(
                f"frames[{k}] has shape {a.shape} but frames[0] has {arrays[0].shape}: "
                "all frames must have the same shape"
            )
    return np.stack(arrays) if arrays else np.zeros((0, 0, 0))
