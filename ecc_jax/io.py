"""Image files in and out: single images, lazily read stacks, grey conversion, dtypes.

Every reader raises ``ValueError`` with the file's name and the reason in words (file not
found, permission denied, an empty file, not an image, a damaged file of a known format,
frames of differing shapes), never a decoder's traceback. Images are numpy arrays
(H, W) grey or (H, W, 3) colour, in the file's dtype; stacks are (N, H, W[, C]). Video
files (mp4, avi, mov, mkv) are read and written through PyAV (FFmpeg).

A leaf of the package: it imports nothing of ``ecc_jax``, so :mod:`ecc_jax.stack` can open
a path it is given, and the CLI reads and writes through it. A new reader of a stack format
is a :class:`LazyStack` subclass here, opened by :func:`open_stack`.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import warnings
from fractions import Fraction
from pathlib import Path

import numpy as np

__all__ = [
    "IMAGE_SUFFIXES",
    "ImageFolder",
    "LazyStack",
    "TiffStack",
    "VIDEO_SUFFIXES",
    "VideoStack",
    "grey",
    "open_stack",
    "os_reason",
    "read_image",
    "to_dtype",
    "video_levels",
    "write_image",
    "write_stack",
    "write_video",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
TIFF_SUFFIXES = (".tif", ".tiff")  # write_stack to such a path: one multi-page TIFF
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv")  # read and written as video
# The encoder of each video container: H.264 at constant quality 18 (visually lossless)
# where the container takes it, else MPEG-4 Part 2 at its two finest quantisers.
VIDEO_CODECS = {
    ".mp4": ("libx264", {"crf": "18"}),
    ".mov": ("libx264", {"crf": "18"}),
    ".mkv": ("libx264", {"crf": "18"}),
    ".avi": ("mpeg4", {"qmin": "1", "qmax": "2"}),
}
DEFAULT_FPS = 25.0  # of a video written from a stack that has no frame rate
GREY_WEIGHTS = np.array([0.2125, 0.7154, 0.0721])  # ITU-R BT.709, as skimage.color.rgb2gray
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


# ----------------------------------------------------------------------------- one image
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


def write_image(path, img: np.ndarray) -> None:
    """Write ``img`` with scikit-image/imageio (the format from the extension).

    Raises ValueError ``cannot write image 'PATH': REASON`` on failure.
    """
    from skimage import io as skio

    try:
        skio.imsave(path, img, check_contrast=False)
    except Exception as err:  # imageio's writers raise many types
        raise ValueError(f"cannot write image {str(path)!r}: {err}") from None


def grey(img: np.ndarray) -> np.ndarray:
    """The luminance (H, W) of a colour image (H, W, C >= 3; ITU-R BT.709 weights of its
    first three channels), float32 (float64 for float64 input); a grey image unchanged."""
    if img.ndim == 2:
        return img
    dtype = np.promote_types(img.dtype, np.float32)
    return img[..., :3].astype(dtype) @ GREY_WEIGHTS.astype(dtype)


def to_dtype(x: np.ndarray, dtype) -> np.ndarray:
    """``x`` (float values on the scale of ``dtype``) converted for writing in ``dtype``:
    rounded and clipped to its range for integers, ``x > 0.5`` for bool, and float32 for
    float16 (kept for wider floats)."""
    dtype = np.dtype(dtype)
    if dtype.kind == "b":
        return x > 0.5
    if dtype.kind in "iu":
        info = np.iinfo(dtype)
        return np.clip(np.rint(x), info.min, info.max).astype(dtype)
    return x.astype(np.promote_types(dtype, np.float32))


# ----------------------------------------------------------------------------- stacks
class LazyStack:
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


class _OpenFile(LazyStack):
    """A stack that holds a file open (``_file``): a context manager, or call :meth:`close`."""

    _file = None

    def close(self) -> None:
        """Release the file."""
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class TiffStack(_OpenFile):
    """The pages of a multi-page TIFF as a lazily read stack (N, H, W[, C]).

    ``stack[i:j]`` decodes pages i..j-1 only (``tifffile``). Use as a context manager, or
    call :meth:`close`, to release the file.

    Args:
        path: the TIFF file.

    Raises:
        ValueError: the file cannot be read or has no pages; a page of another shape or
            dtype than page 0, when it is read (naming the page).

    Examples:
        >>> import os, tempfile, tifffile
        >>> from ecc_jax.io import TiffStack
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     path = os.path.join(tmp, "stack.tif")
        ...     pages = np.arange(3 * 4 * 5, dtype=np.uint16).reshape(3, 4, 5)
        ...     tifffile.imwrite(path, pages, photometric="minisblack")
        ...     with TiffStack(path) as stack:
        ...         print(len(stack), stack.shape, stack.dtype, stack[1:3].shape)
        3 (3, 4, 5) uint16 (2, 4, 5)
    """

    def __init__(self, path):
        import tifffile

        self.path = str(path)
        try:
            self._file = tifffile.TiffFile(self.path)
            self._pages = self._file.pages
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


class VideoStack(_OpenFile):
    """The frames of a video file (mp4, avi, mov, mkv, ...) as a lazily read stack.

    Frames are decoded one at a time by PyAV (FFmpeg), never the whole file: consecutive
    slices (``stack[0:64]``, ``stack[64:128]``, ...) continue one decoder, and a slice that
    starts elsewhere decodes from the start of the file up to it. The shape is
    (N, H, W, 3) RGB uint8 for a colour video, (N, H, W) for a grey one (a ``gray`` pixel
    format, 8 or 16 bits) or with ``grey=True`` (the luma plane, uint8).

    Args:
        path: the video file; its first video stream is read.
        grey: read the luma plane only, (N, H, W), whatever the pixel format.

    Attributes:
        fps: frames per second (the stream's average rate), or None where the container
            does not say.
        path: the file, as a string.

    Raises:
        ValueError: the file cannot be opened or decoded, or holds no video stream, or
            ends before the frame count its container gives (naming the frame).

    Examples:
        >>> import os, tempfile
        >>> from ecc_jax import io
        >>> from ecc_jax.synthetic import shaky_stack
        >>> frames, _ = shaky_stack(8, 32)  # float32 grey levels 0..255
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     path = os.path.join(tmp, "clip.mp4")
        ...     io.write_stack(path, [frames], frames.dtype, len(frames), fps=25)
        ...     with ej.open_stack(path, grey=True) as video:
        ...         print(type(video).__name__, video.shape, video.dtype, video.fps)
        ...         print(np.abs(video[:4] - frames[:4]).mean() < 2.5)  # grey levels, lossy
        VideoStack (8, 32, 32) uint8 25.0
        True
    """

    def __init__(self, path, *, grey: bool = False):
        import av

        self.path = str(path)
        try:
            self._file = av.open(self.path)
        except (av.FFmpegError, OSError) as err:
            raise ValueError(f"cannot read video {self.path!r}: {_av_reason(err)}") from None
        if not self._file.streams.video:
            self._file.close()
            raise ValueError(f"{self.path!r} holds no video stream")
        self._stream = self._file.streams.video[0]
        pix_fmt = self._stream.codec_context.pix_fmt or ""
        self._format = "gray" if grey else _ndarray_format(pix_fmt)
        rate = self._stream.average_rate
        self.fps = float(rate) if rate else None
        self._length = self._stream.frames or self._count_frames()
        self._next, self._decoded = 0, self._decode()
        super().__init__()

    def __len__(self) -> int:
        return self._length

    def _name(self, k: int) -> str:
        return f"frame {k} of {self.path!r}"

    def _frame(self, k: int) -> np.ndarray:
        if k < self._next:  # decode again from the start
            self._next, self._decoded = 0, self._decode()
        try:
            while self._next <= k:
                frame = next(self._decoded)
                self._next += 1
        except StopIteration:
            raise ValueError(
                f"cannot read {self._name(k)}: the video ends after {self._next} frames "
                f"though its container says {self._length}"
            ) from None
        except Exception as err:
            raise ValueError(f"cannot read {self._name(k)}: {_av_reason(err)}") from None
        return frame.to_ndarray(format=self._format)

    def _decode(self):
        self._file.seek(0)
        return self._file.decode(self._stream)

    def _count_frames(self) -> int:
        """The frame count from the packets, for a container that does not give it."""
        count = sum(1 for packet in self._file.demux(self._stream) if packet.size)
        if count == 0:
            raise ValueError(f"video {self.path!r} has no frames")
        return count


def _ndarray_format(pix_fmt: str) -> str:
    """The numpy layout a pixel format decodes to: grey 8 or 16 bits, else RGB 8 bits."""
    if pix_fmt.startswith("gray"):
        return "gray" if pix_fmt in ("gray", "gray8") else "gray16le"
    return "rgb24"


def _av_reason(err: Exception) -> str:
    """An FFmpeg error in words (its message without the errno and path decoration)."""
    return getattr(err, "strerror", None) or str(err)


class ImageFolder(LazyStack):
    """The images of a folder, in sorted file-name order, as a lazily read stack.

    Files with the suffixes of ``IMAGE_SUFFIXES`` (any case) count; others (a CSV, hidden
    files) are ignored. Each frame is read by :func:`read_image` when sliced.

    Args:
        path: the folder.

    Raises:
        ValueError: the folder holds no images; an image of another shape or dtype than
            the first, when it is read (naming the file).

    Examples:
        >>> import os, tempfile
        >>> from ecc_jax.io import ImageFolder, write_image
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     for k in range(3):
        ...         write_image(os.path.join(tmp, f"f{k}.png"), np.full((4, 5), k, np.uint8))
        ...     stack = ImageFolder(tmp)
        ...     print(len(stack), stack.shape, stack.dtype, stack[2].max())
        3 (3, 4, 5) uint8 2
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


def open_stack(path, *, grey: bool = False):
    """A lazily read stack from ``path``.

    Args:
        path: a folder of images (:class:`ImageFolder`), a multi-page TIFF
            (:class:`TiffStack`), a video file with a suffix of ``VIDEO_SUFFIXES``
            (:class:`VideoStack`) or a ``.npy`` array (memory-mapped); str or path-like.
        grey: for a video, read only its luma plane, (N, H, W) uint8.

    Returns:
        A stack (N, H, W[, C]) in the file's dtype, read a slice at a time: ``shape``,
        ``dtype`` and ``stack[i:j]`` (what :func:`ecc_jax.align_stack` takes).

    Raises:
        ValueError: ``path`` does not exist, is of none of these kinds, or cannot be read.

    Examples:
        >>> import os, tempfile
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     np.save(os.path.join(tmp, "frames.npy"), np.zeros((3, 16, 16), np.uint8))
        ...     stack = ej.open_stack(os.path.join(tmp, "frames.npy"))
        ...     print(stack.shape, stack.dtype, stack[1:3].shape)
        ...     del stack
        (3, 16, 16) uint8 (2, 16, 16)
    """
    p = Path(path)
    if p.is_dir():
        return ImageFolder(p)
    if not p.exists():
        raise ValueError(f"no such file or folder: {str(p)!r}")
    suffix = p.suffix.lower()
    if suffix in TIFF_SUFFIXES:
        return TiffStack(p)
    if suffix in VIDEO_SUFFIXES:
        return VideoStack(p, grey=grey)
    if suffix == ".npy":
        try:
            return np.load(p, mmap_mode="r")
        except Exception as err:
            raise ValueError(f"cannot read {str(p)!r}: {err}") from None
    raise ValueError(
        f"{str(p)!r} is not a stack: give a folder of images, a multi-page TIFF, a video "
        f"({', '.join(VIDEO_SUFFIXES)}) or a .npy file"
    )


def write_stack(out: str, chunks, dtype, n: int, fps: float | None = None) -> None:
    """Write ``n`` frames, given as float chunks (b, H, W[, C]), to ``out``.

    Args:
        out: a video file (a suffix of ``VIDEO_SUFFIXES``: :func:`write_video`), a
            multi-page TIFF (``TIFF_SUFFIXES``; BigTIFF past 2 GiB), or an existing folder,
            which gets ``frame_NNNNNN.png`` (8/16-bit) or ``.tif`` (other dtypes).
        chunks: the frames, an iterable of arrays (b, H, W[, C]).
        dtype: the stack's dtype: frames are converted to it (:func:`to_dtype`), and for a
            video to 8 bits (:func:`video_levels`).
        n: the frame count (a TIFF's size decides whether it needs BigTIFF).
        fps: a video's frame rate (default ``DEFAULT_FPS``).

    A file is written under a temporary name beside it and renamed when complete, so a run
    killed while writing leaves the previous file or none, never a truncated one.
    """
    suffix = os.path.splitext(out)[1].lower()
    if suffix in VIDEO_SUFFIXES:
        frames = (f for chunk in chunks for f in video_levels(chunk, dtype))
        write_video(out, frames, DEFAULT_FPS if fps is None else fps)
        return
    frames = (f for chunk in chunks for f in to_dtype(chunk, dtype))
    if suffix not in TIFF_SUFFIXES:
        ext = "png" if np.dtype(dtype) in (np.uint8, np.uint16) else "tif"
        for k, frame in enumerate(frames):
            write_image(os.path.join(out, f"frame_{k:06d}.{ext}"), frame)
        return
    import tifffile

    first = next(frames)
    bigtiff = n * first.nbytes > 2**31  # classic TIFF offsets end at 4 GiB
    photometric = "rgb" if first.ndim == 3 else "minisblack"
    with _replaced_when_done(out) as partial, tifffile.TiffWriter(partial, bigtiff=bigtiff) as tif:
        for frame in itertools.chain([first], frames):
            tif.write(frame, contiguous=True, photometric=photometric)


def video_levels(chunk: np.ndarray, dtype) -> np.ndarray:
    """Frames of a stack of ``dtype`` as 8-bit video levels.

    uint8 and bool stay as they are; other integer types are scaled from their full range
    (a uint16 65535 becomes 255); float frames are taken as grey levels 0..255, as ecc_jax
    never rescales intensities (scale a 0..1 stack by 255 before writing it as video).
    """
    dtype = np.dtype(dtype)
    if dtype.kind in "iu" and dtype.itemsize > 1:
        chunk = np.asarray(chunk, np.float64) * (255 / np.iinfo(dtype).max)
    return to_dtype(chunk, np.uint8)


def write_video(path: str, frames, fps: float) -> None:
    """Encode 8-bit frames (H, W) grey or (H, W, 3) RGB as a video file.

    Args:
        path: the file; its suffix picks the encoder (``VIDEO_CODECS``: H.264 at constant
            quality 18 in mp4, mov and mkv, MPEG-4 Part 2 in avi; about 1 grey level of
            mean error either way), in 4:2:0 chroma, so an odd width or height is padded
            by one black column or row.
        frames: an iterable of uint8 arrays of one shape.
        fps: frames per second.

    Written under a temporary name and renamed when complete (see :func:`write_stack`).
    """
    import av

    codec, options = VIDEO_CODECS[os.path.splitext(path)[1].lower()]
    frames = iter(frames)
    first = next(frames, None)
    if first is None:
        raise ValueError(f"no frames to write to {path!r}")
    height, width = (side + side % 2 for side in first.shape[:2])  # 4:2:0 needs even sides
    layout = "rgb24" if first.ndim == 3 else "gray"
    with _replaced_when_done(path) as partial, av.open(partial, "w") as container:
        stream = container.add_stream(codec, rate=Fraction(fps).limit_denominator(1001))
        stream.options, stream.pix_fmt = options, "yuv420p"
        stream.codec_context.thread_count = 1  # threaded encoders may differ run to run
        stream.height, stream.width = height, width
        for frame in itertools.chain([first], frames):
            pad = [(0, height - frame.shape[0]), (0, width - frame.shape[1])]
            even = np.ascontiguousarray(np.pad(frame, pad + [(0, 0)] * (frame.ndim - 2)))
            container.mux(stream.encode(av.VideoFrame.from_ndarray(even, format=layout)))
        container.mux(stream.encode())


@contextlib.contextmanager
def _replaced_when_done(path: str):
    """A temporary path beside ``path`` (same suffix) that replaces it on success."""
    head, name = os.path.split(path)
    partial = os.path.join(head, f".{name}.partial{os.path.splitext(name)[1]}")
    try:
        yield partial
        os.replace(partial, path)
    finally:
        if os.path.exists(partial):
            os.remove(partial)
