"""Synthetic examples with known warps, to try the library and to test it.

:func:`demo_pair` is the pair of ``ecc-jax demo``; :func:`shaky_stack` a drifting, jittering
sequence for :func:`ecc_jax.align_stack`. Both cut their scenes from
``skimage.data.camera()`` (grey 0..255) and return the true warps in the library's
convention (:mod:`ecc_jax.sampling`): a 3x3 matrix mapping template (reference) points
``(x, y, 1)`` to image (frame) coordinates, so ``image(W @ x) = template(x)``.
"""

from __future__ import annotations

import numpy as np

from .sampling import warp_image

__all__ = [
    "DEMO_SIZE",
    "demo_pair",
    "nonrigid_field",
    "nonrigid_pair",
    "nonrigid_stack",
    "shaky_stack",
]

DEMO_SIZE = 192
"""The template side (px) of :func:`demo_pair`.

Examples:
    >>> from ecc_jax.synthetic import DEMO_SIZE, demo_pair
    >>> demo_pair()[0].shape == (DEMO_SIZE, DEMO_SIZE)
    True
"""


def demo_pair(seed: int = 0):
    """(template, image, true_warp): camera crop, affine-warped, gain/bias 0.8 I + 20, noise 3.

    The template is a central ``DEMO_SIZE`` crop of ``skimage.data.camera()`` halved to
    256x256; the image is the same scene seen through ``true_warp`` (template -> image),
    relit to ``0.8 I + 20`` grey levels, plus Gaussian noise of sigma 3 drawn from ``seed``.

    Args:
        seed: the seed of the noise (``numpy.random.default_rng``).

    Returns:
        template and image (DEMO_SIZE, DEMO_SIZE) float32, true_warp (3, 3) float64.

    Examples:
        >>> from ecc_jax.synthetic import demo_pair
        >>> template, image, true = demo_pair()
        >>> template.shape, image.dtype, true.shape
        ((192, 192), dtype('float32'), (3, 3))
        >>> print(np.round(true, 2))  # about 3 degrees, 2% anisotropic scale, (3.5, -2.25) px
        [[ 1.02 -0.03  3.5 ]
         [ 0.05  0.98 -2.25]
         [ 0.    0.    1.  ]]
        >>> bool(ej.ecc(template, image, true) > 0.99)  # aligned by the true warp
        True
    """
    from skimage import data, transform

    source = transform.downscale_local_mean(data.camera().astype(np.float32), 2)
    offset = (source.shape[0] - DEMO_SIZE) // 2
    theta = np.deg2rad(3.0)
    true_warp = np.array(
        [
            [1.02 * np.cos(theta), 0.02 - np.sin(theta), 3.5],
            [np.sin(theta), 0.98 * np.cos(theta), -2.25],
            [0.0, 0.0, 1.0],
        ]
    )
    shift = _translation(offset, offset)
    shape = (DEMO_SIZE, DEMO_SIZE)
    template = source[offset : offset + DEMO_SIZE, offset : offset + DEMO_SIZE]
    # image(y) = source(shift @ inv(W) @ y), hence image(W @ x) = template(x)
    pull = transform.AffineTransform(matrix=shift @ np.linalg.inv(true_warp))
    scene = transform.warp(source, pull, output_shape=shape, order=1, preserve_range=True)
    noise = np.random.default_rng(seed).normal(0.0, 3.0, shape)
    image = (0.8 * scene + 20.0 + noise).astype(np.float32)
    return template, image, true_warp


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
    """A synthetic shaky sequence with known warps, to try and test :func:`ecc_jax.align_stack`.

    Frame 0 is the central ``size`` x ``size`` crop of ``image`` (default
    ``skimage.data.camera()``, grey 0..255); frame i is the same scene seen through the warp
    ``W_i``, ``frame_i(W_i @ x) = frame_0(x)``, sampled with cubic interpolation (not the
    bilinear model the alignment uses). ``W_0 = I``; ``W_i`` rotates by ``N(0, rotation)``
    degrees about the frame centre and shifts by ``drift * i + N(0, jitter)`` px in (x, y).

    Args:
        n: number of frames.
        size: side of the square frames (px).
        drift: the mean shift per frame (px), (x, y).
        jitter: standard deviation of the random shift of each frame (px).
        rotation: standard deviation of the random rotation of each frame (degrees).
        seed: the seed of the random draws (``numpy.random.default_rng``).
        image: the scene, a grey (H, W) image larger than ``size``; default the camera.

    Returns:
        frames (n, size, size) float32 and warps (n, 3, 3) float64: frame 0 -> frame i
        coordinates, the warps of ``align_stack(frames, reference=0)``.

    Examples:
        >>> from ecc_jax.synthetic import shaky_stack
        >>> frames, warps = shaky_stack(5, 32)
        >>> frames.shape, frames.dtype, warps.shape
        ((5, 32, 32), dtype('float32'), (5, 3, 3))
        >>> bool(np.array_equal(warps[0], np.eye(3)))
        True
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


def nonrigid_field(
    shape: tuple[int, int],
    *,
    amplitude: float = 3.0,
    wavelength: float = 2.5,
    rotation: float = 1.0,
    shift=(1.5, -1.0),
) -> np.ndarray:
    """A smooth non-rigid displacement field (H, W, 2) with a known closed form.

    ``field[y, x] = (dx, dy)``, in pixels, maps the template pixel (x, y) to the image point
    (x + dx, y + dy) (the convention of :func:`ecc_jax.align_patches`): a rotation by
    ``rotation`` degrees about the centre and a ``shift`` (x, y), plus a non-rigid part, two
    low-frequency sinusoids per component (wavelengths ``wavelength`` and 1.3 ``wavelength``
    image sides, at most ``amplitude`` px each way), that no global warp absorbs.

    Args:
        shape: (H, W) of the template grid.
        amplitude: the non-rigid part's largest displacement per component (px).
        wavelength: the sinusoids' shorter wavelength, in image sides (H or W).
        rotation: the global rotation (degrees).
        shift: the global shift (x, y) (px).

    Returns:
        (H, W, 2) float64 field.

    Examples:
        >>> from ecc_jax.synthetic import nonrigid_field
        >>> field = nonrigid_field((64, 64), rotation=0.0, shift=(0.0, 0.0))
        >>> field.shape, bool(np.abs(field).max() <= 3.0)
        ((64, 64, 2), True)
    """
    H, W = shape
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    return _field_at(np.stack([x, y], axis=-1), shape, amplitude, wavelength, rotation, shift)


def _field_at(p: np.ndarray, shape, amplitude, wl, rotation, shift) -> np.ndarray:
    """:func:`nonrigid_field`'s closed form at points p (..., 2) = (x, y)."""
    H, W = shape
    x, y = p[..., 0], p[..., 1]
    u, v = x / W, y / H
    a = amplitude / 2
    dx = a * (
        np.sin(2 * np.pi * (u / wl + v / (1.3 * wl)) + 0.4) + np.sin(2 * np.pi * v / wl - 1.0)
    )
    dy = a * (
        np.sin(2 * np.pi * (v / wl - u / (1.3 * wl)) + 1.3) + np.sin(2 * np.pi * u / wl + 0.5)
    )
    theta = np.deg2rad(rotation)
    cx, cy = (W - 1) / 2, (H - 1) / 2
    rx = np.cos(theta) * (x - cx) - np.sin(theta) * (y - cy) + cx - x
    ry = np.sin(theta) * (x - cx) + np.cos(theta) * (y - cy) + cy - y
    return np.stack([dx + rx + shift[0], dy + ry + shift[1]], axis=-1)


def nonrigid_pair(
    size: int = 256,
    *,
    amplitude: float = 3.0,
    noise: float = 2.0,
    seed: int = 0,
    image=None,
    wavelength: float = 2.5,
    rotation: float = 1.0,
    shift=(1.5, -1.0),
):
    """(template, image, true_field): a real image deformed by a known smooth non-rigid field.

    The template is the central ``size`` x ``size`` crop of ``image`` (default
    ``skimage.data.camera()``, grey 0..255); the image is the same scene seen through
    :func:`nonrigid_field`, ``image(x + field(x)) = template(x)`` (the inverse map solved by
    fixed-point iteration on the closed form; cubic resampling of the whole scene, so the
    border has content), relit to ``0.9 I + 10`` grey levels, plus Gaussian noise of sigma
    ``noise``.

    Args:
        size: side of the square template and image (px).
        amplitude: the non-rigid part's largest displacement per component (px).
        noise: standard deviation of the noise (grey levels).
        seed: the seed of the noise (``numpy.random.default_rng``).
        image: the scene, a grey (H, W) image larger than ``size``; default the camera.
        wavelength: the non-rigid part's wavelength, as :func:`nonrigid_field`'s.
        rotation: the global rotation (degrees), as :func:`nonrigid_field`'s.
        shift: the global shift (x, y) (px), as :func:`nonrigid_field`'s.

    Returns:
        template and image (size, size) float32, true_field (size, size, 2) float64.

    Examples:
        >>> from ecc_jax.synthetic import nonrigid_pair
        >>> template, image, true = nonrigid_pair(64)
        >>> template.shape, image.dtype, true.shape
        ((64, 64), dtype('float32'), (64, 64, 2))
        >>> aligned = ej.warp_field(image, true, interpolation="cubic")  # undone by the field
        >>> bool(np.abs(aligned - (0.9 * template + 10))[8:-8, 8:-8].mean() < 3)
        True
    """
    from .sampling import sample

    if image is None:
        from skimage import data

        image = data.camera()
    source = np.asarray(image, dtype=np.float32)
    shape = (size, size)
    spec = dict(amplitude=amplitude, wavelength=wavelength, rotation=rotation, shift=shift)
    true = nonrigid_field(shape, **spec)
    y0, x0 = (source.shape[0] - size) // 2, (source.shape[1] - size) // 2
    template = source[y0 : y0 + size, x0 : x0 + size]
    # image(q) = template(p) where p + field(p) = q: p = q - field(p), a contraction
    q = np.stack(np.meshgrid(np.arange(size), np.arange(size)), axis=-1).astype(np.float64)
    p = q.copy()
    for _ in range(50):
        p = q - _field_at(p, shape, *spec.values())
    values, _ = sample(source, (p + (x0, y0)).reshape(-1, 2), interpolation="cubic")
    scene = np.asarray(values).reshape(shape)
    noise_ = np.random.default_rng(seed).normal(0.0, noise, shape)
    return template, (0.9 * scene + 10.0 + noise_).astype(np.float32), true


def nonrigid_stack(n: int, size: int = 128, *, amplitude: float = 3.0, seed: int = 0, **pair):
    """A non-rigidly drifting sequence with known fields, for :func:`ecc_jax.align_stack`.

    Frame 0 is :func:`nonrigid_pair`'s template; frame i > 0 its image with the non-rigid
    part grown linearly to ``amplitude`` at the last frame, the global shift drifting to
    (1.5, -1) px and the rotation to 1 degree (noise seeded ``seed + i``).

    Args:
        n: number of frames (>= 2).
        size: side of the square frames (px).
        amplitude: the last frame's non-rigid amplitude (px).
        seed: the first seed of the noise.
        **pair: other options of :func:`nonrigid_pair` (``noise``, ``image``).

    Returns:
        frames (n, size, size) float32 and fields (n, size, size, 2) float64: frame 0 ->
        frame i, ``fields[0] = 0``.

    Examples:
        >>> from ecc_jax.synthetic import nonrigid_stack
        >>> frames, fields = nonrigid_stack(3, 32)
        >>> frames.shape, fields.shape, float(np.abs(fields[0]).max())
        ((3, 32, 32), (3, 32, 32, 2), 0.0)
    """
    frames, fields = [], []
    for i in range(n):
        s = i / max(n - 1, 1)
        kwargs = dict(amplitude=amplitude * s, rotation=s, shift=(1.5 * s, -1.0 * s))
        template, image, field = nonrigid_pair(size, seed=seed + i, **kwargs, **pair)
        frames.append(template if i == 0 else image)
        fields.append(field)
    return np.stack(frames), np.stack(fields)
