"""The state of one :func:`ecc_jax.align_stack` run, chunk by chunk: :class:`Run`.

What a run holds fixed (options, reference, mesh, settings) and carries from chunk to chunk
(the tracking warp, the running mean of ``reference="mean"``). :mod:`.run` drives it;
:mod:`.patches` and :mod:`.freeform` extend it to non-rigid alignment.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from ..checks import SEARCH, check_bool, check_choice, check_init, check_int
from ..matrices import as_matrix3
from ..results import Status
from ..sampling import float_dtype
from .mesh import Mesh, align_sharded
from .options import MASKS, align_options, describe, digest
from .table import StackAlignment

ON_FAILURE = ("last", "identity")


class Run:
    """What one :func:`align_stack` call holds fixed (options, reference, mesh, settings)
    and what it carries from chunk to chunk (the tracking warp, the running mean)."""

    def __init__(
        self, stack, reference, motion, init, batch_size, track, on_failure, devices, align_kwargs
    ):
        self.stack = stack
        self.batch_size = check_int(batch_size, "batch_size", 1)
        self.chunk_size = stack.chunk_size(self.batch_size)
        self.track = check_bool(track, "track")
        self.on_failure = check_choice(on_failure, "on_failure", ON_FAILURE)
        options = align_options(motion, align_kwargs)
        self.masks = {k: np.asarray(options.pop(k)) for k in MASKS if k in options}
        self.start = self._start_warp(init, options)
        self.options = tuple(sorted(options.items()))
        self.interpolation = options["interpolation"]
        self.dtype = float_dtype(stack.dtype)
        self.first = stack.read(0, 1)[0]
        self.template, self.mean = self._reference(reference)
        self.grid = self.stack.frame_shape[:2] if self.template is None else self.template.shape[:2]
        self.mesh = Mesh(devices, self.chunk_size)
        self.last_good = self.start
        self.settings = self._settings(motion, reference, init, options)

    def _settings(self, motion, reference, init, options: dict) -> dict:
        """What the results depend on, as JSON values (the CSV's first line)."""
        return {
            "format": 1,
            "motion": motion,
            "frames": self.stack.n,
            "frame_shape": list(self.stack.frame_shape),
            "dtype": str(self.stack.dtype),
            "first_frame": digest(self.first),
            "reference": describe(reference),
            "init": describe(init),
            "batch_size": self.batch_size,
            "track": self.track,
            "on_failure": self.on_failure,
            "options": {
                k: describe(v)
                for k, v in sorted({**options, **self.masks}.items())
                if k not in ("motion", "init")
            },
        }

    def _start_warp(self, init, options: dict) -> np.ndarray:
        """The start warp (3, 3) float64; ``init="search"`` goes on to align instead."""
        checked = check_init(init)  # None, "search" or a matrix of the right shape
        if checked is None:
            return np.eye(3)
        if isinstance(checked, str):
            if self.track:
                raise ValueError("init='search' searches every frame: it needs track=False")
            options["init"] = SEARCH
            return np.eye(3)
        # the values as given: check_init's copy is in the compute dtype, and this warp is
        # also the fallback a failed frame reports
        W = as_matrix3(np.asarray(init, dtype=np.float64))
        if not np.all(np.isfinite(W)):
            raise ValueError(f"init must be a finite 3x3 or 2x3 warp, got {init!r}")
        return W

    def _reference(self, reference):
        """(template, None) for a fixed reference, (None, running mean) for ``"mean"``."""
        if isinstance(reference, str):
            if reference != "mean":
                raise ValueError(f"reference must be an int, an image or 'mean', got {reference!r}")
            return None, RunningMean(self.first)
        if isinstance(reference, bool):
            raise TypeError("reference must be an int, an image or 'mean', got a bool")
        if isinstance(reference, int | np.integer):
            n = self.stack.n
            if not -n <= reference < n:
                raise ValueError(f"reference index {reference} is out of range for {n} frames")
            k = int(reference) % n
            return self.stack.read(k, k + 1)[0].astype(self.dtype), None
        image = np.asarray(reference)
        channels = self.stack.frame_shape[2:]
        if (
            image.ndim not in (2, 3)
            or image.shape[2:] != channels
            or image.dtype.kind not in "buif"
        ):
            wanted = "(h, w)" if not channels else f"(h, w, {channels[0]})"
            raise ValueError(
                f"reference image must have shape {wanted} like the frames "
                f"{self.stack.frame_shape}, got {image.shape} ({image.dtype})"
            )
        return image.astype(self.dtype), None

    def restore(self, done: StackAlignment) -> None:
        """Take up the tracking warp and the running mean after the frames in ``done``."""
        if done.ok.any():
            self.last_good = done.warps[done.ok][-1]
        if self.mean is None:
            return
        motion = self._motion(done)
        for i, j in self.stack.chunks(0, self.chunk_size):
            if i >= len(done):
                break
            self.mean.add(self._warped(self.stack.read(i, j), motion[i:j]), done.ok[i:j])

    def chunks(self, start: int) -> Iterator[StackAlignment]:
        """The results of every chunk from frame ``start`` on; the next chunk is read while
        the current one is aligned (JAX dispatches asynchronously)."""
        ranges = list(self.stack.chunks(start, self.chunk_size))
        frames = self.stack.read(*ranges[0]) if ranges else None
        for k in range(len(ranges)):
            pending = self._dispatch(frames)
            upcoming = self.stack.read(*ranges[k + 1]) if k + 1 < len(ranges) else None
            yield self._finish(pending, frames)
            frames = upcoming

    def _dispatch(self, frames: np.ndarray):
        return align_sharded(*self._inputs(frames), mesh=self.mesh.mesh, options=self.options)

    def _inputs(self, frames: np.ndarray) -> tuple:
        """The chunk's template, frames, start warps and masks, on the mesh."""
        template = self.template if self.mean is None else self.mean.image().astype(self.dtype)
        start = self.last_good if self.track else self.start
        inits = np.broadcast_to(start, (len(frames), 3, 3))
        mesh = self.mesh
        return (
            mesh.replicated(template),
            mesh.rows(frames),
            mesh.rows(inits, self.dtype, fill=np.nan),  # a padding row: NONFINITE, no pass
            {k: mesh.replicated(m) for k, m in self.masks.items()},
        )

    def _finish(self, pending, frames: np.ndarray) -> StackAlignment:
        """The chunk's rows from its pending results; the running mean takes its frames."""
        rows = self._rows(self.mesh.gather(pending, len(frames)))
        if self.mean is not None:
            self.mean.add(self._warped(frames, self._motion(rows)), rows.ok)
        return rows

    def _rows(self, arrays: list[np.ndarray]) -> StackAlignment:
        """The table of a chunk's gathered results (warp, rho, status, iterations and
        corner_std first), failed frames with their fallback warps."""
        warp, rho, status, iterations, corner_std = arrays[:5]
        status = status.astype(np.int32)
        ok = np.asarray(Status.ok(status), dtype=bool)
        warps = self._fallback(warp.astype(np.float64), ok)
        rho, iterations = rho.astype(np.float64), iterations.astype(np.int32)
        corner_std = corner_std.astype(np.float64)
        return StackAlignment(warps, rho, status, iterations, self.settings, corner_std)

    def _fallback(self, warps: np.ndarray, ok: np.ndarray) -> np.ndarray:
        """Failed frames get the last good warp before them (or the identity); the last
        good warp is carried on."""
        for k in range(len(warps)):
            if ok[k]:
                self.last_good = warps[k].copy()
            else:
                warps[k] = self.last_good if self.on_failure == "last" else np.eye(3)
        return warps

    def _motion(self, rows: StackAlignment) -> np.ndarray:
        """What :meth:`_warped` warps each frame of ``rows`` by (here its warp)."""
        return rows.warps

    def _warped(self, frames: np.ndarray, motion: np.ndarray) -> np.ndarray:
        """The frames on the reference grid (NaN where not valid), for the running mean."""
        return self.mesh.warp(frames, motion, self.grid, self.interpolation, np.nan)


class RunningMean:
    """The per-pixel mean of aligned frames (NaN = not valid), accumulated in float64."""

    def __init__(self, first: np.ndarray):
        self.first = first.astype(np.float64)  # the value of pixels no frame covers
        self.total = np.zeros_like(self.first)
        self.count = np.zeros(first.shape[:2] + (1,) * (first.ndim - 2))

    def add(self, aligned: np.ndarray, ok: np.ndarray) -> None:
        """Add the frames ``aligned[ok]`` (b, h, w[, C]); a pixel counts where it is valid."""
        aligned = aligned[ok].astype(np.float64)
        valid = np.isfinite(aligned)
        if aligned.ndim == 4:
            valid = valid.all(axis=-1, keepdims=True)
        self.total += np.where(valid, aligned, 0.0).sum(axis=0)
        self.count += valid.sum(axis=0)

    def image(self) -> np.ndarray:
        return np.where(self.count > 0, self.total / np.maximum(self.count, 1), self.first)
