"""Image files in and out: single images, lazily read stacks, grey conversion, dtypes.

Every reader raises ``ValueError`` with the file's name and the reason in words (file not
found, permission denied, an empty file, not an image, a damaged file of a known format,
frames of differing shapes), never a decoder's traceback. Images are numpy arrays
(H, W) grey or (H, W, 3) colour, in the file's dtype; stacks are (N, H, W[, C]).

A leaf of the package: it imports nothing of ``ecc_jax``, so :mod:`ecc_jax.stack` can open
a path it is given, and the CLI reads and writes through it. A new reader of a stack format
is a :class:`LazyStack` subclass here, opened by :func:`open_stack`.
"""

from __future__ import annotations

import itertools
import os
import warnings
from pathlib import Path

import numpy as np

__all__ = [
    "IMAGE_SUFFIXES",
    "ImageFolder",
    "LazyStack",
    "TiffStack",
    "grey",
    "open_stack",
    "os_reason",
    "read_image",
    "to_dtype",
    "write_image",
    "write_stack",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
TIFF_SUFFIXES = (".tif", ".tiff")  # write_stack to such a path: one multi-page TIFF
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


class TiffStack(LazyStack):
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


class ImageFolder(LazyStack):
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
    multi-page TIFF (:class:`TiffStack`) or a ``.npy`` array (memory-mapped).

    Args:
        path: a folder, a ``.tif``/``.tiff`` file or a ``.npy`` file (str or path-like).

    Returns:
        A stack (N, H, W[, C]) in the file's dtype, read a slice at a time: ``shape``,
        ``dtype`` and ``stack[i:j]`` (what :func:`ecc_jax.align_stack` takes).

    Raises:
        ValueError: for a missing path, another kind of file, or an unreadable one.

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


def write_stack(out: str, chunks, dtype, n: int) -> None:
    """Write ``n`` frames, given as float chunks (b, H, W[, C]), in ``dtype``
    (:func:`to_dtype`): one multi-page TIFF if ``out`` ends in ``TIFF_SUFFIXES`` (BigTIFF
    past 2 GiB), else into the existing folder ``out`` as ``frame_NNNNNN.png`` (8/16-bit)
    or ``.tif`` (other dtypes)."""
    frames = (f for chunk in chunks for f in to_dtype(chunk, dtype))
    if not out.lower().endswith(TIFF_SUFFIXES):
        ext = "png" if np.dtype(dtype) in (np.uint8, np.uint16) else "tif"
        for k, frame in enumerate(frames):
            write_image(os.path.join(out, f"frame_{k:06d}.{ext}"), frame)
        return
    import tifffile

    first = next(frames)
    bigtiff = n * first.nbytes > 2**31  # classic TIFF offsets end at 4 GiB
    photometric = "rgb" if first.ndim == 3 else "minisblack"
    with tifffile.TiffWriter(out, bigtiff=bigtiff) as tif:
        for frame in itertools.chain([first], frames):
            tif.write(frame, contiguous=True, photometric=photometric)
