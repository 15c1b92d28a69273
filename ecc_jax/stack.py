"""Stacks: align every frame of a long stack to one reference, chunked, sharded, streamed.

:func:`align_stack` reads ``batch_size`` frames at a time (``np.asarray(frames[i:j])``), so a
numpy memmap, a multi-page TIFF (:class:`TiffStack`) or a folder of images
(:class:`ImageFolder`) larger than memory streams through with at most two chunks in host
memory. Each chunk is padded to one fixed length (one compiled program for the whole stack)
and split over a 1-D :class:`jax.sharding.Mesh` of devices (axis ``"batch"``), where every
device runs :func:`ecc_jax.align_batch` on its share under :func:`jax.shard_map`: one CPU,
several GPUs, or several hosts under :func:`jax.distributed.initialize` run the same code.
The per-frame table (warp, rho, status, iterations) can be appended to a CSV chunk by chunk;
a run pointed at an existing CSV resumes where it stopped and gives the same CSV.

Warps follow the library's convention (:mod:`ecc_jax.sampling`): ``warps[i]`` is a 3x3 matrix
mapping reference (template) points ``(x, y, 1)`` to coordinates in frame ``i`` (OpenCV's
``warpMatrix``), so frame ``i`` aligned is frame ``i`` sampled at ``warps[i] @ x`` over the
reference grid (:func:`warp_stack`).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import inspect
import io
import json
import os
import warnings
from collections.abc import Callable, Iterator, Sequence
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from .align import align, align_batch
from .results import Status
from .sampling import float_dtype, warp_image

__all__ = [
    "ImageFolder",
    "StackAlignment",
    "TiffStack",
    "align_stack",
    "open_stack",
    "read_image",
    "shaky_stack",
    "warp_stack",
]

AXIS = "batch"  # the mesh axis the frames of a chunk are split over
OK_STATUSES = (Status.CONVERGED, Status.MAX_ITERS)
ON_FAILURE = ("last", "identity")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
# Leading bytes of the formats read_image names when a file of that format fails to decode.
SIGNATURES = {
    b"\x89PNG\r\n\x1a\n": "PNG",
    b"\xff\xd8\xff": "JPEG",
    b"II*\x00": "TIFF",
    b"MM\x00*": "TIFF",
    b"II+\x00": "BigTIFF",
    b"MM\x00+": "BigTIFF",
    b"BM": "BMP",
    b"GIF8": "GIF",
}
CSV_TAG = "# ecc_jax.align_stack "  # the first line of a stack CSV: this tag and the settings
# align's keywords that align_stack passes on, with their defaults (init and motion are its
# own; history is not kept)
ALIGN_OPTIONS = {
    name: p.default
    for name, p in inspect.signature(align).parameters.items()
    if name not in ("template", "image", "init", "motion", "history")
}
MASKS = ("template_mask", "image_mask")


# ----------------------------------------------------------------------------- readers
def read_image(path) -> np.ndarray:
    """One 2-D grey (H, W) or colour (H, W, 3) image from a file (PNG, JPEG, TIFF, ...).

    An alpha channel is dropped. Raises ValueError ``cannot read image 'PATH': REASON``
    when it cannot be read, with the reason in words: file not found, permission denied,
    a folder, an empty file, not an image file (unknown format), a damaged file of a known
    format, or not a single grey or colour image.
    """
    from skimage import io as skio

    name = str(path)
    head = _head(name)
    try:
        with warnings.catch_warnings():  # imageio's plugin probing warns on unknown files
            warnings.simplefilter("ignore", DeprecationWarning)
            img = np.asarray(skio.imread(name))
    except Exception as err:  # imageio/tifffile/PIL raise many types; none is a traceback
        kind = next((f for sig, f in SIGNATURES.items() if head.startswith(sig)), None)
        detail = (str(err).strip().splitlines() or [type(err).__name__])[0]
        reason = f"damaged {kind} file ({detail})" if kind else "not an image file (unknown format)"
        raise ValueError(f"cannot read image {name!r}: {reason}") from None
    if img.ndim == 3 and img.shape[-1] in (2, 4):  # grey+alpha or RGBA
        img = img[..., :-1]
    if img.ndim == 3 and img.shape[-1] == 1:
        img = img[..., 0]
    is_image = img.ndim == 2 or (img.ndim == 3 and img.shape[-1] == 3)
    if not is_image or img.dtype.kind not in "buif" or min(img.shape[:2]) < 2:
        raise ValueError(
            f"cannot read image {name!r}: not a single grey or colour image "
            f"(shape {img.shape}, {img.dtype})"
        )
    return img


def _head(name: str) -> bytes:
    """The first bytes of the file ``name``; ValueError in words if it cannot be opened or is
    empty."""
    try:
        with open(name, "rb") as f:
            head = f.read(16)
    except OSError as err:
        raise ValueError(f"cannot read image {name!r}: {os_reason(err)}") from None
    if not head:
        raise ValueError(f"cannot read image {name!r}: the file is empty (0 bytes)")
    return head


def os_reason(err: OSError) -> str:
    """Why a file could not be opened, in words (``file not found``, ``permission denied``...)."""
    if isinstance(err, FileNotFoundError):
        return "file not found"
    if isinstance(err, PermissionError):
        return "permission denied"
    if isinstance(err, IsADirectoryError):
        return "it is a folder, not a file"
    return (err.strerror or str(err)).lower()


class _LazyStack:
    """Frames read on demand: ``len``, ``shape`` (N, H, W[, C]), ``dtype``, ``stack[i:j]``.

    Subclasses give ``__len__``, ``_frame(k)`` and ``_name(k)``; every frame read is checked
    against the first one's shape and dtype, and a mismatch names the frame.
    """

    def __init__(self):
        first = self._frame(0)
        self._first = (first.shape, first.dtype)
        self.shape = (len(self), *first.shape)
        self.dtype = first.dtype
        self.ndim = len(self.shape)

    def __getitem__(self, key) -> np.ndarray:
        if isinstance(key, slice):
            frames = [self._checked(k) for k in range(*key.indices(len(self)))]
            return np.stack(frames) if frames else np.empty((0, *self.shape[1:]), self.dtype)
        k = int(key)
        if not -len(self) <= k < len(self):
            raise IndexError(f"frame index {k} is out of range for {len(self)} frames")
        return self._checked(k % len(self))

    def __array__(self, dtype=None, copy=None):
        return np.asarray(self[:], dtype=dtype)

    def _checked(self, k: int) -> np.ndarray:
        frame = self._frame(k)
        if (frame.shape, frame.dtype) != self._first:
            raise ValueError(
                f"{self._name(k)} has shape {frame.shape} ({frame.dtype}) but {self._name(0)} "
                f"has {self._first[0]} ({self._first[1]}): all frames must have the same shape "
                "and dtype"
            )
        return frame


class TiffStack(_LazyStack):
    """The pages of a multi-page TIFF as a lazily read stack (N, H, W[, C]).

    ``stack[i:j]`` decodes pages i..j-1 only (``tifffile``). Use as a context manager, or
    call :meth:`close`, to release the file.
    """

    def __init__(self, path):
        import tifffile

        self.path = str(path)
        try:
            self._tiff = tifffile.TiffFile(self.path)
            self._pages = self._tiff.pages
            self._pages.cache = False  # keep memory flat over many pages
            self._length = len(self._pages)
        except Exception as err:
            raise ValueError(f"cannot read TIFF {self.path!r}: {err}") from None
        if self._length == 0:
            raise ValueError(f"TIFF {self.path!r} has no pages")
        super().__init__()

    def __len__(self) -> int:
        return self._length

    def _name(self, k: int) -> str:
        return f"page {k} of {self.path!r}"

    def _frame(self, k: int) -> np.ndarray:
        try:
            return np.asarray(self._pages[k].asarray())
        except Exception as err:
            raise ValueError(f"cannot read {self._name(k)}: {err}") from None

    def close(self) -> None:
        self._tiff.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class ImageFolder(_LazyStack):
    """The images of a folder, in sorted file-name order, as a lazily read stack.

    Files with the suffixes of ``IMAGE_SUFFIXES`` (any case) count; others (a CSV, hidden
    files) are ignored. Each frame is read by :func:`read_image` when sliced.
    """

    def __init__(self, path):
        self.path = str(path)
        names = sorted(
            name
            for name in os.listdir(self.path)
            if not name.startswith(".") and name.lower().endswith(IMAGE_SUFFIXES)
        )
        if not names:
            raise ValueError(f"folder {self.path!r} holds no images ({', '.join(IMAGE_SUFFIXES)})")
        self.files = [os.path.join(self.path, name) for name in names]
        super().__init__()

    def __len__(self) -> int:
        return len(self.files)

    def _name(self, k: int) -> str:
        return repr(self.files[k])

    def _frame(self, k: int) -> np.ndarray:
        return read_image(self.files[k])


def open_stack(path):
    """A lazily read stack from ``path``: a folder of images (:class:`ImageFolder`), a
    multi-page TIFF (:class:`TiffStack`) or a ``.npy`` array (memory-mapped)."""
    p = Path(path)
    if p.is_dir():
        return ImageFolder(p)
    if not p.exists():
        raise ValueError(f"no such file or folder: {str(p)!r}")
    suffix = p.suffix.lower()
    if suffix in (".tif", ".tiff"):
        return TiffStack(p)
    if suffix == ".npy":
        try:
            return np.load(p, mmap_mode="r")
        except Exception as err:
            raise ValueError(f"cannot read {str(p)!r}: {err}") from None
    raise ValueError(
        f"{str(p)!r} is not a stack: give a folder of images, a multi-page TIFF or a .npy file"
    )


class _Frames:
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


# ----------------------------------------------------------------------------- the result
@dataclasses.dataclass(frozen=True, eq=False)
class StackAlignment:
    """The per-frame table of :func:`align_stack` (host numpy arrays, leading axis N).

    Attributes:
        warps: (N, 3, 3) float64; ``warps[i]`` maps reference (x, y, 1) to frame i's
            coordinates (OpenCV's ``warpMatrix``). A failed frame holds its fallback warp.
        rho: (N,) float64 correlation coefficient at the warp ``align`` returned.
        status: (N,) int32 :class:`~ecc_jax.Status` codes; a failed frame keeps its own.
        iterations: (N,) int32 iterations at the finest pyramid level.
        settings: the run's settings, as in the CSV's first line (motion, reference,
            batch size, tracking, fallback, align options, the stack's size).
    """

    warps: np.ndarray
    rho: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    settings: dict

    def __len__(self) -> int:
        return len(self.status)

    @property
    def ok(self) -> np.ndarray:
        """(N,) bool: the status is CONVERGED or MAX_ITERS."""
        return np.isin(self.status, OK_STATUSES)

    @property
    def failed(self) -> np.ndarray:
        """Indices of the frames whose alignment failed (they hold the fallback warp)."""
        return np.flatnonzero(~self.ok)

    def to_csv(self, path) -> None:
        """Write the table as CSV (the format of ``align_stack(out=...)``, resumable)."""
        with open(path, "w", newline="") as f:
            f.write(_csv_header(self.settings))
            f.write(_csv_rows(self, 0))

    @classmethod
    def from_csv(cls, path) -> StackAlignment:
        """Read a table written by :meth:`to_csv` or ``align_stack(out=...)``."""
        table, _ = _read_csv(path)
        return table


TABLE_FIELDS = ("warps", "rho", "status", "iterations")


def _empty_table(settings: dict) -> StackAlignment:
    empty = np.zeros(0)
    ints = empty.astype(np.int32)
    return StackAlignment(np.zeros((0, 3, 3)), empty, ints, ints, settings)


def _concat(parts: list[StackAlignment]) -> StackAlignment:
    arrays = {f: np.concatenate([getattr(p, f) for p in parts]) for f in TABLE_FIELDS}
    return StackAlignment(**arrays, settings=parts[0].settings)


def _slice(table: StackAlignment, start: int, stop: int) -> StackAlignment:
    arrays = {f: getattr(table, f)[start:stop] for f in TABLE_FIELDS}
    return StackAlignment(**arrays, settings=table.settings)


# ----------------------------------------------------------------------------- CSV
def _warp_columns(motion: str) -> list[str]:
    """OpenCV's warpMatrix entries, row-major: 2x3 (6) or, for homographies, 3x3 (9)."""
    rows = 3 if motion == "homography" else 2
    return [f"m{r}{c}" for r in range(rows) for c in range(3)]


def _csv_header(settings: dict) -> str:
    columns = ["frame", *_warp_columns(settings["motion"]), "rho", "status", "iterations"]
    return CSV_TAG + json.dumps(settings) + "\n" + ",".join(columns) + "\n"


def _csv_rows(table: StackAlignment, first: int) -> str:
    """One line per frame; floats as ``repr`` so they read back exactly."""
    entries = len(_warp_columns(table.settings["motion"]))
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    for k in range(len(table)):
        warp = table.warps[k].reshape(9)[:entries]
        writer.writerow(
            [
                first + k,
                *(repr(float(v)) for v in warp),
                repr(float(table.rho[k])),
                Status.describe(table.status[k]),
                int(table.iterations[k]),
            ]
        )
    return out.getvalue()


def _read_csv(path) -> tuple[StackAlignment, list[int]]:
    """The table in ``path`` and the byte offset where each complete row ends.

    A last line without its newline (a run killed while writing) is ignored.
    """
    with open(path, "rb") as f:
        tag, columns = f.readline(), f.readline()
        if not tag.startswith(CSV_TAG.encode()) or not columns.endswith(b"\n"):
            raise ValueError(f"{str(path)!r} is not an align_stack CSV (no '{CSV_TAG.strip()}')")
        try:
            settings = json.loads(tag[len(CSV_TAG) :])
            entries = len(_warp_columns(settings["motion"]))
        except (ValueError, KeyError) as err:
            raise ValueError(f"{str(path)!r}: unreadable settings line: {err}") from None
        offsets, rows = [len(tag) + len(columns)], []
        for k, line in enumerate(f):
            if not line.endswith(b"\n"):
                break
            rows.append(_parse_row(line.decode(), k, entries, path))
            offsets.append(offsets[-1] + len(line))
    warps = np.tile(np.eye(3), (len(rows), 1, 1))
    warps.reshape(-1, 9)[:, :entries] = [r[0] for r in rows]
    table = StackAlignment(
        warps=warps,
        rho=np.array([r[1] for r in rows], dtype=np.float64),
        status=np.array([r[2] for r in rows], dtype=np.int32),
        iterations=np.array([r[3] for r in rows], dtype=np.int32),
        settings=settings,
    )
    return table, offsets


def _parse_row(line: str, k: int, entries: int, path):
    fields = next(csv.reader([line]))
    try:
        if len(fields) != entries + 4 or int(fields[0]) != k:
            raise ValueError(f"expected frame {k} with {entries + 4} fields")
        warp = [float(v) for v in fields[1 : 1 + entries]]
        return warp, float(fields[-3]), Status[fields[-2]].value, int(fields[-1])
    except (ValueError, KeyError) as err:
        raise ValueError(f"{str(path)!r}, row of frame {k}: {err}: {line.strip()!r}") from None


class _Table:
    """The per-frame results so far, appended to the CSV ``path`` (if any) chunk by chunk.

    An existing, non-empty ``path`` with the same settings is resumed: its rows are kept up
    to the last whole chunk (rows past it, from a run killed mid-chunk, are cut off), and
    the run goes on from there. A new file is created with the first chunk, so a run that
    fails before aligning anything leaves none. Only process 0 writes (``jax.distributed``).
    """

    def __init__(self, path, settings: dict, batch_size: int):
        self.path, self.settings, self.parts = path, settings, [_empty_table(settings)]
        self.writes = path is not None and jax.process_index() == 0
        self.started = path is not None and os.path.exists(path) and os.path.getsize(path) > 0
        if self.started:
            self._resume(batch_size)

    def _resume(self, batch_size: int) -> None:
        table, offsets = _read_csv(self.path)
        _check_same_settings(self.path, table.settings, self.settings)
        n = self.settings["frames"]
        keep = len(table) if len(table) == n else len(table) // batch_size * batch_size
        if self.writes:
            with open(self.path, "r+b") as f:
                f.truncate(offsets[keep])
        self.parts.append(_slice(table, 0, keep))

    @property
    def done(self) -> int:
        return sum(len(p) for p in self.parts)

    def result(self) -> StackAlignment:
        return _concat(self.parts)

    def append(self, rows: StackAlignment) -> None:
        if self.writes:
            with open(self.path, "a" if self.started else "w", newline="") as f:
                f.write("" if self.started else _csv_header(self.settings))
                f.write(_csv_rows(rows, self.done))
            self.started = True
        self.parts.append(rows)


def _flat(settings: dict) -> dict:
    """The settings with the align options as top-level keys."""
    return {**{k: v for k, v in settings.items() if k != "options"}, **settings.get("options", {})}


def _check_same_settings(path, found: dict, wanted: dict) -> None:
    found, wanted = _flat(found), _flat(json.loads(json.dumps(wanted)))  # tuples as lists
    differ = [
        f"{key}: {found.get(key)!r} there, {wanted.get(key)!r} here"
        for key in sorted(set(found) | set(wanted))
        if found.get(key) != wanted.get(key)
    ]
    if differ:
        raise ValueError(
            f"out {str(path)!r} holds a run with other settings ({'; '.join(differ)}): "
            "delete it to start over, or choose another out"
        )


# ----------------------------------------------------------------------------- align_stack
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
    **align_kwargs,
) -> StackAlignment:
    """Align every frame of a stack to one reference, ``batch_size`` frames at a time.

    Args:
        frames: a stack (N, H, W) or (N, H, W, C): an array, a numpy memmap, anything with
            ``shape``, ``dtype`` and slicing (:class:`TiffStack`, :class:`ImageFolder`), a
            list of equal-shape images, or a path (see :func:`open_stack`). Only
            ``frames[i:j]`` is read, one chunk at a time (and the next one while the
            current one is aligned), so memory stays at about two chunks.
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
            warp row-major, OpenCV's warpMatrix; 9 entries for homographies), one row per
            frame. If ``out`` exists, the run resumes: frames it already holds (up to its
            last whole chunk) are not aligned again, the tracking warp and the running
            mean are restored from it (the mean by re-warping those frames), and the
            finished CSV is the one an uninterrupted run writes. Other settings (motion,
            reference, options, frame count, ...) raise ValueError.
        progress: show a tqdm progress bar (stderr) with the count of failed frames.
        callback: optional ``callback(done, total)`` after each chunk is recorded (for a
            custom progress display; an exception from it stops the run, resumable).
        devices: the devices of the mesh (default :func:`jax.devices`: every device of
            every process). Results do not depend on the device count (up to rounding).
        **align_kwargs: options of :func:`ecc_jax.align` shared by all frames: ``method``,
            ``max_iters``, ``tol``, ``rho_tol``, ``levels``, ``blur_sigma``,
            ``interpolation`` (also used to warp frames for the mean), ``solver``, and
            ``template_mask`` (h, w) / ``image_mask`` (H, W).

    Returns:
        A :class:`StackAlignment`: ``warps`` (N, 3, 3), ``rho``, ``status``,
        ``iterations`` (N,), ``settings``; ``.failed`` lists the failed frames.

    Raises:
        TypeError, ValueError: for a bad argument, a frame of another shape or an
            unreadable file (naming it), or an ``out`` written with other settings.

    Under ``jax.distributed``, every process calls ``align_stack`` on the same frames
    (each reads every chunk; each device aligns its share); process 0 writes ``out``.
    """
    stack = _Frames(frames)
    run = _Run(stack, reference, motion, init, batch_size, track, on_failure, devices, align_kwargs)
    table = _Table(None if out is None else os.fspath(out), run.settings, batch_size)
    if table.done < stack.n:
        run.restore(table.result())
    from tqdm import tqdm

    failed = len(table.result().failed)
    with tqdm(total=stack.n, initial=table.done, unit="frame", disable=not progress) as bar:
        for rows in run.chunks(table.done):
            table.append(rows)
            failed += len(rows.failed)
            bar.set_postfix(failed=failed, refresh=False)
            bar.update(len(rows))
            if callback is not None:
                callback(table.done, stack.n)
    return table.result()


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
            :class:`StackAlignment` of :func:`align_stack`.
        shape: (h, w) of the reference grid (default: the frames' (H, W)).
        interpolation: ``"linear"`` or ``"cubic"``, as :func:`ecc_jax.warp_image`.
        fill: value where a sample is not valid (outside the frame).
        batch_size: frames per chunk; devices: the mesh, as for :func:`align_stack`.

    Yields:
        Arrays (b, h, w[, C]) of the frames' float dtype (float32 for integer frames),
        b = ``batch_size`` except for the last; ``np.concatenate(list(...))`` for all.
    """
    stack = _Frames(frames)
    warps = np.asarray(getattr(warps, "warps", warps), dtype=np.float64)
    if warps.shape not in ((stack.n, 3, 3), (stack.n, 2, 3)):
        raise ValueError(
            f"warps must have shape ({stack.n}, 3, 3) or ({stack.n}, 2, 3), got {warps.shape}"
        )
    if warps.shape[1] == 2:
        warps = np.concatenate([warps, np.tile([[[0.0, 0.0, 1.0]]], (stack.n, 1, 1))], axis=1)
    shape = stack.frame_shape[:2] if shape is None else tuple(int(s) for s in shape)
    mesh = _Mesh(devices, min(_check_int(batch_size, "batch_size"), stack.n))
    for i, j in stack.chunks(0, batch_size):
        yield mesh.warp(stack.read(i, j), warps[i:j], shape, interpolation, fill)


def shaky_stack(
    n: int,
    size: int = 64,
    *,
    drift: tuple[float, float] = (0.05, 0.03),
    jitter: float = 0.5,
    rotation: float = 0.2,
    seed: int = 0,
    image=None,
) -> tuple[np.ndarray, np.ndarray]:
    """A synthetic shaky sequence with known warps, to try and test :func:`align_stack`.

    Frame 0 is the central ``size`` x ``size`` crop of ``image`` (default
    ``skimage.data.camera()``, grey 0..255); frame i is the same scene seen through the warp
    ``W_i``, ``frame_i(W_i @ x) = frame_0(x)``, sampled with cubic interpolation (not the
    bilinear model the alignment uses). ``W_0 = I``; ``W_i`` rotates by ``N(0, rotation)``
    degrees about the frame centre and shifts by ``drift * i + N(0, jitter)`` px in (x, y).

    Returns:
        frames (n, size, size) float32 and warps (n, 3, 3) float64: frame 0 -> frame i
        coordinates, the warps of ``align_stack(frames, reference=0)``.
    """
    if image is None:
        from skimage import data

        image = data.camera()
    source = np.asarray(image, dtype=np.float32)
    rng = np.random.default_rng(seed)
    c = (size - 1) / 2
    crop = _translation((source.shape[1] - size) / 2, (source.shape[0] - size) / 2)
    warps = np.tile(np.eye(3), (n, 1, 1))
    for i in range(1, n):
        theta = np.deg2rad(rng.normal(0.0, rotation))
        cos, sin = np.cos(theta), np.sin(theta)
        spin = np.array([[cos, -sin, 0.0], [sin, cos, 0.0], [0.0, 0.0, 1.0]])
        shift = np.asarray(drift) * i + rng.normal(0.0, jitter, 2)
        warps[i] = _translation(*(shift + c)) @ spin @ _translation(-c, -c)
    frames = [
        np.asarray(warp_image(source, crop @ np.linalg.inv(W), (size, size), interpolation="cubic"))
        for W in warps
    ]
    return np.stack(frames), warps


def _translation(tx: float, ty: float) -> np.ndarray:
    return np.array([[1.0, 0.0, tx], [0.0, 1.0, ty], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------- internals
class _Run:
    """What one :func:`align_stack` call holds fixed (options, reference, mesh, settings)
    and what it carries from chunk to chunk (the tracking warp, the running mean)."""

    def __init__(
        self, stack, reference, motion, init, batch_size, track, on_failure, devices, align_kwargs
    ):
        self.stack = stack
        self.batch_size = _check_int(batch_size, "batch_size")
        self.track = _check_bool(track, "track")
        self.on_failure = _check_choice(on_failure, "on_failure", ON_FAILURE)
        options = _align_options(motion, align_kwargs)
        self.masks = {k: np.asarray(options.pop(k)) for k in MASKS if k in options}
        self.start = self._start_warp(init, options)
        self.options = tuple(sorted(options.items()))
        self.interpolation = options["interpolation"]
        self.dtype = float_dtype(stack.dtype)
        self.first = stack.read(0, 1)[0]
        self.template, self.mean = self._reference(reference)
        self.grid = self.stack.frame_shape[:2] if self.template is None else self.template.shape[:2]
        self.mesh = _Mesh(devices, min(self.batch_size, stack.n))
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
            "first_frame": _digest(self.first),
            "reference": _describe(reference),
            "init": _describe(init),
            "batch_size": self.batch_size,
            "track": self.track,
            "on_failure": self.on_failure,
            "options": {
                k: _describe(v)
                for k, v in sorted({**options, **self.masks}.items())
                if k not in ("motion", "init")
            },
        }

    def _start_warp(self, init, options: dict) -> np.ndarray:
        if isinstance(init, str) and init == "search":
            if self.track:
                raise ValueError("init='search' searches every frame: it needs track=False")
            options["init"] = "search"
            return np.eye(3)
        if init is None:
            return np.eye(3)
        W = np.asarray(init, dtype=np.float64)
        if W.shape not in ((3, 3), (2, 3)) or not np.all(np.isfinite(W)):
            raise ValueError(
                f"init must be None, 'search' or a finite 3x3 or 2x3 warp, got {init!r}"
            )
        return np.vstack([W[:2], [0.0, 0.0, 1.0]]) if W.shape == (2, 3) else W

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
        template = self.template if self.mean is None else self.mean.image().astype(self.dtype)
        start = self.last_good if self.track else self.start
        inits = np.broadcast_to(start, (len(frames), 3, 3))
        mesh = self.mesh
        return _align_sharded(
            mesh.replicated(template),
            mesh.rows(frames, self.dtype),
            mesh.rows(inits, self.dtype),
            {k: mesh.replicated(m) for k, m in self.masks.items()},
            mesh=mesh.mesh,
            options=self.options,
        )

    def _finish(self, pending, frames: np.ndarray) -> StackAlignment:
        warp, rho, status, iterations = self.mesh.gather(pending, len(frames))
        status = status.astype(np.int32)
        ok = np.isin(status, OK_STATUSES)
        warps = self._fallback(warp.astype(np.float64), ok)
        if self.mean is not None:
            self.mean.add(self._warped(frames, warps), ok)
        rho, iterations = rho.astype(np.float64), iterations.astype(np.int32)
        return StackAlignment(warps, rho, status, iterations, self.settings)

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


class _Mesh:
    """A 1-D mesh of ``devices`` over the frames of a chunk, padded to ``length`` rows (the
    chunk size rounded up to a multiple of the device count)."""

    def __init__(self, devices, batch_size: int):
        devices = list(jax.devices() if devices is None else devices)
        if not devices:
            raise ValueError("devices must hold at least one device")
        self.mesh = Mesh(np.array(devices), (AXIS,))
        self.length = -(-batch_size // len(devices)) * len(devices)

    def rows(self, x: np.ndarray, dtype) -> jax.Array:
        """``x`` (b, ...) in ``dtype``, zero-padded to ``length`` rows, split over the devices."""
        padded = np.zeros((self.length, *x.shape[1:]), jax.dtypes.canonicalize_dtype(dtype))
        padded[: len(x)] = x
        return _put(padded, NamedSharding(self.mesh, P(AXIS)))

    def replicated(self, x: np.ndarray) -> jax.Array:
        return _put(
            np.asarray(x, jax.dtypes.canonicalize_dtype(x.dtype)), NamedSharding(self.mesh, P())
        )

    def gather(self, arrays, n: int) -> list[np.ndarray]:
        """The first ``n`` rows of each sharded array, on the host (from every process)."""
        return [np.asarray(a)[:n] for a in multihost_utils.process_allgather(arrays, tiled=True)]

    def warp(self, frames, warps, shape, interpolation: str, fill) -> np.ndarray:
        dtype = float_dtype(frames.dtype)
        aligned = _warp_rows(
            self.rows(frames, dtype),
            self.rows(warps, dtype),
            fill,
            shape=shape,
            interpolation=interpolation,
        )
        return self.gather([aligned], len(frames))[0]


def _put(x: np.ndarray, sharding: NamedSharding) -> jax.Array:
    """A global array from a host array every process holds in full."""
    return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])


@partial(jax.jit, static_argnames=("mesh", "options"))
def _align_sharded(template, frames, inits, masks, *, mesh: Mesh, options: tuple):
    """Align each frame (rows split over ``mesh``) to ``template`` with ``align_batch``,
    each device its own rows (on the CPU one pair after another). Returns the warps,
    rho, status and iterations, split like the frames."""

    def per_device(template, frames, inits, masks):
        templates = jnp.broadcast_to(template, (frames.shape[0], *template.shape))
        kwargs = {"init": inits, **dict(options), **masks}
        res = align_batch(templates, frames, **kwargs)
        return res.warp, res.rho, res.status, res.iterations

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


def _align_options(motion, kwargs: dict) -> dict:
    unknown = sorted(set(kwargs) - set(ALIGN_OPTIONS))
    if unknown:
        raise TypeError(
            f"align_stack got unexpected keyword arguments {unknown}; "
            f"the align options it passes on are {sorted(ALIGN_OPTIONS)}"
        )
    options = {**ALIGN_OPTIONS, **kwargs, "motion": motion}  # defaults explicit: one key
    options = {k: v for k, v in options.items() if not (k in MASKS and v is None)}
    if isinstance(options.get("max_iters"), list):
        options["max_iters"] = tuple(options["max_iters"])
    for name in MASKS:
        if name in options and np.ndim(options[name]) != 2:
            raise ValueError(
                f"{name} must be one 2-D mask shared by all frames, got shape "
                f"{np.shape(options[name])}"
            )
    for name, value in options.items():
        if name not in MASKS:
            try:
                hash(value)
            except TypeError:
                raise TypeError(
                    f"{name} must be a hashable (static) value, got {value!r}"
                ) from None
    return options


def _digest(x) -> str:
    x = np.ascontiguousarray(x)
    data = f"{x.dtype}{x.shape}".encode() + x.tobytes()
    return hashlib.sha1(data, usedforsecurity=False).hexdigest()[:16]


def _describe(value):
    """A JSON value standing for an option: arrays by shape and digest, others by value."""
    if value is None or isinstance(value, str | bool | int | float):
        return value
    if isinstance(value, np.ndarray | jax.Array | np.generic):
        array = np.asarray(value)
        if array.ndim == 0:
            return array.item()
        return {"shape": list(array.shape), "sha1": _digest(array)}
    if isinstance(value, tuple | list):
        return [_describe(v) for v in value]
    return repr(value)


def _check_int(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


def _check_bool(value, name: str) -> bool:
    if not isinstance(value, bool | np.bool_):
        raise TypeError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def _check_choice(value, name: str, choices) -> str:
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}")
    return value
