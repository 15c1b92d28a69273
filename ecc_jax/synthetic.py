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

__all__ = ["DEMO_SIZE", "demo_pair", "shaky_stack"]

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
