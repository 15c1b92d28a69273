"""Aligning a stack: :func:`align_stack` (the run, chunk by chunk) and :func:`warp_stack`.

:func:`align_stack` reads ``batch_size`` frames at a time (``np.asarray(frames[i:j])``, see
:mod:`.frames`), so a numpy memmap, a multi-page TIFF or a folder of images larger than
memory streams through with at most two chunks in host memory. Each chunk runs on the
device mesh of :mod:`.mesh`; the per-frame table (:mod:`.table`) can be appended to a CSV
chunk by chunk, and a run pointed at an existing CSV resumes where it stopped and gives
the same CSV.

Warps follow the library's convention (:mod:`ecc_jax.sampling`): ``warps[i]`` is a 3x3 matrix
mapping reference (template) points ``(x, y, 1)`` to coordinates in frame ``i`` (OpenCV's
``warpMatrix``), so frame ``i`` aligned is frame ``i`` sampled at ``warps[i] @ x`` over the
reference grid (:func:`warp_stack`).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence

import jax
import numpy as np

from ..checks import SEARCH, check_bool, check_choice, check_init, check_int
from ..results import Status
from ..sampling import float_dtype
from ..warps import as_matrix3
from .distributed import check_same_start, collective
from .frames import Frames
from .mesh import Mesh, align_sharded
from .options import MASKS, align_options, describe, digest
from .table import StackAlignment, Table

__all__ = ["align_stack", "warp_stack"]

ON_FAILURE = ("last", "identity")


def align_stack(
    frames,
    reference: int | str | np.ndarray = 0,
    *,
    motion: str = "affine",
    init=None,
    batch_size: int = 64,
    track: bool = True,
    on_failure: str = "last",
    out=None,
    progress: bool = True,
    callback: Callable[[int, int], None] | None = None,
    devices: Sequence[jax.Device] | None = None,
    patches=None,
    **align_kwargs,
) -> StackAlignment:
    """Align every frame of a stack to one reference, ``batch_size`` frames at a time.

    Args:
        frames: a stack (N, H, W) or (N, H, W, C): an array, a numpy memmap, anything with
            ``shape``, ``dtype`` and slicing (:class:`ecc_jax.io.TiffStack`,
            :class:`ecc_jax.io.ImageFolder`), a list of equal-shape images, or a path (see
            :func:`ecc_jax.open_stack`). Only ``frames[i:j]`` is read, one chunk at a time
            (and the next one while the current one is aligned), so memory stays at about
            two chunks.
        reference: the template every frame is aligned to:

            * an int: the frame of that index (negative counts from the end);
            * an array (h, w[, C]) with the frames' channel count: that image (it may be
              smaller than the frames: its grid is the output grid);
            * ``"mean"``: the running mean of the aligned frames. Chunk 0 is aligned to
              frame 0; chunk k > 0 to the per-pixel mean, on frame 0's grid, of all frames
              aligned in chunks 0..k-1 that did not fail (each warped onto the grid by its
              warp; a pixel counts only where its sample is valid; a pixel no frame covers
              takes frame 0's value). The result depends on ``batch_size``.
        motion: the warp model, as in :func:`ecc_jax.align`.
        init: the start warp, (3, 3) or (2, 3), or None for the identity: the start of
            every frame of chunk 0 (and of every frame with ``track=False``), and the
            fallback of a failed frame that has no good predecessor. ``"search"``
            (a global translation search per frame) needs ``track=False``.
        batch_size: frames per chunk (>= 1): read, aligned and written together. The
            chunk is padded to a multiple of the device count and split evenly over the
            devices; the last chunk is padded to the same length, so the whole stack runs
            one compiled program. Larger chunks use an accelerator better; smaller ones
            track drift more closely.
        track: start every frame of chunk k > 0 from the last good warp before the
            chunk (that of the last frame, in stack order, whose status is CONVERGED or
            MAX_ITERS), instead of from ``init``. Frames of one chunk are aligned in
            parallel, so they share that start: tracking follows a drift that moves less
            than the method's capture range within one chunk.
        on_failure: the warp a failed frame (status NONFINITE, DEGENERATE or NO_OVERLAP)
            gets: ``"last"``, the last good warp before it in stack order (``init`` if
            none), or ``"identity"``. Its status, rho and iterations are kept as they are:
            a failed frame is reported, never dropped.
        out: optional CSV path for the per-frame table, written chunk by chunk (flushed
            after each). A first line ``# ecc_jax.align_stack {settings JSON}``, a header
            ``frame,m00,m01,m02,m10,m11,m12[,m20,m21,m22],rho,status,iterations`` (the
            warp row-major, OpenCV's warpMatrix; 9 entries for homographies; with
            ``uncertainty=True`` then ``corner_std0..3``, px), one row per frame. If
            ``out`` exists, the run resumes: frames it already holds (up to its last
            whole chunk) are not aligned again, the tracking warp and the running
            mean are restored from it (the mean by re-warping those frames), and the
            finished CSV is the one an uninterrupted run writes. Other settings (motion,
            reference, options, frame count, ...) raise ValueError.
        progress: show a tqdm progress bar (stderr) with the count of failed frames.
        callback: optional ``callback(done, total)`` after each chunk is recorded (for a
            custom progress display; an exception from it stops the run, resumable).
        devices: the devices of the mesh (default :func:`jax.devices`: every device of
            every process). Results do not depend on the device count (up to rounding).
        patches: None (rigid), or non-rigid alignment by patches
            (:func:`ecc_jax.align_patches`, ``motion`` its global motion): a grid (gy, gx),
            ``"GYxGX"``, or a dict of ``grid``, ``overlap``, ``motion`` (the patches'),
            ``min_rho``. The result is then a :class:`~ecc_jax.stack.patches.PatchStackAlignment`
            (the global warps, plus each frame's patch warps, ``.field(k)`` its dense field),
            and with ``out`` the patch warps go to ``<out stem>.patches.csv``, written and
            resumed with ``out`` (:mod:`ecc_jax.stack.patches`). ``reference="mean"``
            averages the frames aligned by their global warps.
        **align_kwargs: options of :func:`ecc_jax.align` shared by all frames: ``method``,
            ``max_iters``, ``tol``, ``rho_tol``, ``levels``, ``blur_sigma``,
            ``interpolation`` (also used to warp frames for the mean), ``solver``,
            ``uncertainty`` (each frame's ``corner_std``), and ``template_mask`` (h, w) /
            ``image_mask`` (H, W).

    Returns:
        A :class:`StackAlignment`: ``warps`` (N, 3, 3), ``rho``, ``status``,
        ``iterations`` (N,), ``settings``, ``corner_std`` (N, 4; NaN without
        ``uncertainty=True``); ``.failed`` lists the failed frames.

    Raises:
        TypeError, ValueError: for a bad argument, a frame of another shape or an
            unreadable file (naming it), or an ``out`` written with other settings.

    Under ``jax.distributed``, every process calls ``align_stack`` on the same frames
    (each reads every chunk; each device aligns its share); process 0 writes ``out``.

    Examples:
        >>> from ecc_jax.synthetic import shaky_stack
        >>> frames, true = shaky_stack(8, 32)  # (8, 32, 32): frame i = frame 0 seen through true[i]
        >>> res = ej.align_stack(frames, motion="euclidean", batch_size=4, progress=False)
        >>> res.warps.shape, res.failed
        ((8, 3, 3), array([], dtype=int64))
        >>> bool(np.all(ej.corner_error(res.warps, true, (32, 32)) < 0.5))  # px
        True
    """
    stack = Frames(frames)
    args = (stack, reference, motion, init, batch_size, track, on_failure, devices, align_kwargs)
    path = None if out is None else os.fspath(out)
    if patches is None:
        run = _Run(*args)
        table = Table(path, run.settings, batch_size)
    else:
        from .patches import PatchRun, PatchTables

        run = PatchRun(patches, *args)
        table = PatchTables(path, run.settings, batch_size)
    if out is not None:
        check_same_start(table.done, out)
    if table.done < stack.n:
        run.restore(table.result())
    from tqdm import tqdm

    failed = len(table.result().failed)
    with (
        tqdm(total=stack.n, initial=table.done, unit="frame", disable=not progress) as bar,
        collective(lambda: _where(table, stack.n, run.batch_size, out)),
    ):
        for rows in run.chunks(table.done):
            table.append(rows)
            failed += len(rows.failed)
            bar.set_postfix(failed=failed, refresh=False)
            bar.update(len(rows))
            if callback is not None:
                callback(table.done, stack.n)
    return table.result()


def _where(table: Table, n: int, batch_size: int, out) -> str:
    """Where a run that lost a process stopped, and what its CSV holds."""
    done = table.done
    doing = f"while aligning frames {done}..{min(done + batch_size, n) - 1}."
    if out is None:
        return f"{doing} Nothing is saved (no out=)."
    held = f"frames 0..{done - 1}" if done else "no frame yet"
    return f"{doing} {os.fspath(out)!r} holds {held} (written by process 0)."


def warp_stack(
    frames,
    warps,
    shape: tuple[int, int] | None = None,
    *,
    interpolation: str = "linear",
    fill: float = 0.0,
    batch_size: int = 64,
    devices: Sequence[jax.Device] | None = None,
) -> Iterator[np.ndarray]:
    """The aligned frames, one chunk at a time: frame i sampled at ``warps[i] @ x``.

    Args:
        frames: a stack as for :func:`align_stack` (read ``batch_size`` frames at a time).
        warps: (N, 3, 3) or (N, 2, 3) warps (reference -> frame coordinates), or the
            :class:`StackAlignment` of :func:`align_stack`; that of a run with ``patches``
            warps each frame by its dense field (:func:`ecc_jax.warp_field`).
        shape: (h, w) of the reference grid (default: the frames' (H, W)).
        interpolation: ``"linear"`` or ``"cubic"``, as :func:`ecc_jax.warp_image`.
        fill: value where a sample is not valid (outside the frame).
        batch_size: frames per chunk.
        devices: the devices of the mesh, as for :func:`align_stack`.

    Yields:
        Arrays (b, h, w[, C]) of the frames' float dtype (float32 for integer frames),
        b = ``batch_size`` except for the last; ``np.concatenate(list(...))`` for all.

    Raises:
        ValueError: for warps of the wrong shape.

    Examples:
        With the true warps of a synthetic stack, the aligned frames are much closer to
        frame 0 than the frames (up to interpolation, away from the border):

        >>> from ecc_jax.synthetic import shaky_stack
        >>> frames, true = shaky_stack(4)
        >>> aligned = np.concatenate(list(ej.warp_stack(frames, true, batch_size=2)))
        >>> aligned.shape, aligned.dtype
        ((4, 64, 64), dtype('float32'))
        >>> def gap(frame):  # mean |frame - frame 0| inside, grey levels
        ...     return np.abs(frame[8:-8, 8:-8] - frames[0, 8:-8, 8:-8]).mean()
        >>> bool(gap(aligned[3]) < gap(frames[3]) / 2)
        True
    """
    stack = Frames(frames)
    if getattr(warps, "patch_warps", None) is not None:  # a run with patches: by its fields
        from .patches import warp_patch_stack

        yield from warp_patch_stack(stack, warps, interpolation, fill, batch_size)
        return
    warps = np.asarray(getattr(warps, "warps", warps), dtype=np.float64)
    if warps.shape not in ((stack.n, 3, 3), (stack.n, 2, 3)):
        raise ValueError(
            f"warps must have shape ({stack.n}, 3, 3) or ({stack.n}, 2, 3), got {warps.shape}"
        )
    if warps.shape[1] == 2:
        warps = np.concatenate([warps, np.tile([[[0.0, 0.0, 1.0]]], (stack.n, 1, 1))], axis=1)
    shape = stack.frame_shape[:2] if shape is None else tuple(int(s) for s in shape)
    mesh = Mesh(devices, min(check_int(batch_size, "batch_size", 1), stack.n))
    for i, j in stack.chunks(0, batch_size):
        with collective(f"while warping frames {i}..{j - 1}."):
            aligned = mesh.warp(stack.read(i, j), warps[i:j], shape, interpolation, fill)
        yield aligned


class _Run:
    """What one :func:`align_stack` call holds fixed (options, reference, mesh, settings)
    and what it carries from chunk to chunk (the tracking warp, the running mean)."""

    def __init__(
        self, stack, reference, motion, init, batch_size, track, on_failure, devices, align_kwargs
    ):
        self.stack = stack
        self.batch_size = check_int(batch_size, "batch_size", 1)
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
        self.mesh = Mesh(devices, min(self.batch_size, stack.n))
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
            return None, _RunningMean(self.first)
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
        for i, j in self.stack.chunks(0, self.batch_size):
            if i >= len(done):
                break
            self.mean.add(self._warped(self.stack.read(i, j), done.warps[i:j]), done.ok[i:j])

    def chunks(self, start: int) -> Iterator[StackAlignment]:
        """The results of every chunk from frame ``start`` on; the next chunk is read while
        the current one is aligned (JAX dispatches asynchronously)."""
        ranges = list(self.stack.chunks(start, self.batch_size))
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
            mesh.rows(frames, self.dtype),
            mesh.rows(inits, self.dtype),
            {k: mesh.replicated(m) for k, m in self.masks.items()},
        )

    def _finish(self, pending, frames: np.ndarray) -> StackAlignment:
        warp, rho, status, iterations, corner_std = self.mesh.gather(pending, len(frames))
        status = status.astype(np.int32)
        ok = np.asarray(Status.ok(status), dtype=bool)
        warps = self._fallback(warp.astype(np.float64), ok)
        if self.mean is not None:
            self.mean.add(self._warped(frames, warps), ok)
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

    def _warped(self, frames: np.ndarray, warps: np.ndarray) -> np.ndarray:
        return self.mesh.warp(frames, warps, self.grid, self.interpolation, np.nan)


class _RunningMean:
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
