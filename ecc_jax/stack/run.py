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

from ..checks import check_int
from .chunks import Run
from .distributed import check_same_start, collective
from .frames import Frames
from .freeform import FreeformRun, FreeformStackAlignment, FreeformTables, warp_freeform_stack
from .mesh import Mesh
from .patches import PatchRun, PatchTables, warp_patch_stack
from .table import StackAlignment, Table

__all__ = ["align_stack", "warp_stack"]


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
    freeform=None,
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
        batch_size: the most frames per chunk (>= 1): a chunk is read, aligned and
            written together. The stack goes in the fewest such chunks, as equal as they
            go (100 frames at 64 as two chunks of 50), each padded to one length, a
            multiple of the device count, and split evenly over the devices: the whole
            stack runs one compiled program, and a padding row, which costs about what a
            frame does, stays rare. Larger chunks use an accelerator better; smaller ones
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
        freeform: None, or non-rigid alignment by a cubic B-spline field per frame
            (:func:`ecc_jax.align_freeform`, directly: no global alignment first, each
            frame from the field of its start warp, or with ``init="search"`` and
            ``track=False`` from its own translation search): a grid (gy, gx) of cells, ``"GYxGX"``,
            or a dict of ``grid``, ``levels``, ``blur_sigma``, ``max_iters``, ``tol``,
            ``smoothness`` (defaults :data:`ecc_jax.freeform.FREEFORM_DEFAULTS`, ``tol``
            0.03 px). ``motion`` must be ``"affine"``, and the only align options are
            ``template_mask`` and ``image_mask``. The result is then a
            :class:`~ecc_jax.stack.freeform.FreeformStackAlignment`: ``warps`` holds each
            field's least-squares affine fit over the reference grid (what ``track`` and
            ``on_failure`` use), ``rho``, ``status`` and ``iterations`` the finest level's,
            ``control`` the control displacements (``.field(k)`` the dense field); with
            ``out`` they go to ``<out stem>.freeform.csv``, written and resumed with ``out``
            (:mod:`ecc_jax.stack.freeform`). ``reference="mean"`` averages the frames
            warped by their fields. Not with ``patches``.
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
    if patches is not None and freeform is not None:
        raise ValueError("patches and freeform are two non-rigid models: give one of them")
    if patches is not None:
        run = PatchRun(patches, *args)
        table = PatchTables(path, run.settings, run.chunk_size)
    elif freeform is not None:
        run = FreeformRun(freeform, *args)
        table = FreeformTables(path, run.settings, run.chunk_size)
    else:
        run = Run(*args)
        table = Table(path, run.settings, run.chunk_size)
    if out is not None:
        check_same_start(table.done, out)
    if table.done < stack.n:
        run.restore(table.result())
    from tqdm import tqdm

    failed = len(table.result().failed)
    with (
        tqdm(total=stack.n, initial=table.done, unit="frame", disable=not progress) as bar,
        collective(lambda: _where(table, stack.n, run.chunk_size, out)),
    ):
        for rows in run.chunks(table.done):
            table.append(rows)
            failed += len(rows.failed)
            bar.set_postfix(failed=failed, refresh=False)
            bar.update(len(rows))
            if callback is not None:
                callback(table.done, stack.n)
    return table.result()


def _where(table: Table, n: int, chunk_size: int, out) -> str:
    """Where a run that lost a process stopped, and what its CSV holds."""
    done = table.done
    doing = f"while aligning frames {done}..{min(done + chunk_size, n) - 1}."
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
            or ``freeform`` warps each frame by its dense field (:func:`ecc_jax.warp_field`;
            ``shape`` is then the run's reference grid).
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
        yield from warp_patch_stack(stack, warps, interpolation, fill, batch_size)
        return
    if isinstance(warps, FreeformStackAlignment):  # by its B-spline fields
        yield from warp_freeform_stack(stack, warps, interpolation, fill, batch_size)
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
