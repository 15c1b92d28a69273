"""The ECC objective: masked zero-mean statistics, the correlation rho, and the problem data.

For a template ``T`` on its grid (the paper's reference image I_r and target area)
and an image ``I`` sampled at warped positions (the paper's I_w), with the valid
pixels ``V`` (inside both masks, every interpolation tap inside the image):

    rho = sum_{k in V, c} tbar_kc ibar_kc / (||tbar|| ||ibar||),

where ``tbar``/``ibar`` are zero-mean *per channel* over ``V`` (eq. 4 of the paper;
for colour, the formula of ``cv2.computeECC``: channels summed, norms over all
channels). Every statistic runs over ``V`` only.
"""

from __future__ import annotations

import math
from functools import partial, reduce
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .matrices import apply_warp
from .sampling import (
    as_image,
    as_mask,
    as_warp,
    check_interpolation,
    gaussian_blur,
    image_gradients,
    prepare_source,
    sample_planes,
    template_grid,
)

__all__ = [
    "Problem",
    "build_problem",
    "centre",
    "correlation",
    "correlation_of_sums",
    "ecc",
    "eps",
    "erode",
    "masked_mean",
    "no_variance",
]


def masked_mean(x: Float[Array, "K C ..."], valid: Bool[Array, " K"]) -> Float[Array, " C ..."]:
    """The mean of ``x`` over its valid rows (0 where there are none)."""
    v = valid.reshape(valid.shape + (1,) * (x.ndim - 1))
    return jnp.where(v, x, 0).sum(axis=0) / jnp.maximum(valid.sum(), 1)


def centre(x: Float[Array, "K C ..."], valid: Bool[Array, " K"]) -> Float[Array, "K C ..."]:
    """Zero-mean per channel (and trailing column) over the valid rows; 0 on invalid rows."""
    v = valid.reshape(valid.shape + (1,) * (x.ndim - 1))
    return jnp.where(v, x - masked_mean(x, valid), 0)


def correlation(
    template: Float[Array, "K C"], warped: Float[Array, "K C"], valid: Bool[Array, " K"]
) -> Float[Array, ""]:
    """rho of eq. (4) over the valid pixels; NaN where a side is flat or nothing is valid."""
    t, i = centre(template, valid), centre(warped, valid)
    return correlation_of_sums(jnp.sum(t * i), jnp.sum(t * t), jnp.sum(i * i))


def correlation_of_sums(
    t_dot_i: Float[Array, ""], t_norm2: Float[Array, ""], i_norm2: Float[Array, ""]
) -> Float[Array, ""]:
    """rho from the centred sums ``tbar . ibar``, ``||tbar||^2``, ``||ibar||^2``; NaN where a
    norm is zero. Every rho of the library (sampled, one-pass or closed-form) is this."""
    denom2 = jnp.maximum(t_norm2, 0) * jnp.maximum(i_norm2, 0)
    defined = denom2 > 0
    return jnp.where(defined, t_dot_i / jnp.sqrt(jnp.where(defined, denom2, 1)), jnp.nan)


def no_variance(
    centred2: Float[Array, ""], n: Array, scale2: Float[Array, ""], rounding2=0.0
) -> Bool[Array, ""]:
    """True when a signal is flat: its variation is at the rounding level of its values.

    ``centred2`` is the sum of its ``n`` squared deviations from the mean, ``scale2`` the
    square of its values' magnitude, ``rounding2`` any rounding error already in
    ``centred2`` (e.g. from one-pass sums). Flat means ``centred2 <= rounding2 + n
    (100 eps)^2 scale2``: no step can be taken on it.
    """
    tiny = 100 * eps(centred2)
    return centred2 <= rounding2 + jnp.maximum(n, 1) * tiny**2 * scale2


def eps(x: Array) -> float:
    """Machine epsilon of ``x``'s dtype."""
    return float(jnp.finfo(x.dtype).eps)


class Problem(NamedTuple):
    """One template/image pair, prepared once for an iterative method (all traced arrays).

    Attributes:
        grid: (K, 2) template pixel centres (x, y), K = Ht * Wt, row-major.
        template: (K, C) template intensities (prefiltered).
        template_valid: (K,) template pixels inside ``template_mask`` (and, for methods
            that use template gradients, whose gradient stencil is inside it too).
        template_gradients: (K, C, 2) d/dx, d/dy of the template, or None.
        image: (H, W, C) the image (prefiltered), zero where its mask (before the
            erosion for gradients) is not valid: what gradients are taken of.
        image_valid: (H, W) the image pixels an interpolation tap may use; None when
            every pixel may (no image mask, no trimmed blur): a constant plane would
            be rebuilt in every iteration of a loop.
        source: the image packed by :func:`ecc_jax.sampling.prepare_source`: its C
            channels, then (if requested) d/dx and d/dy (C each), then invalidity.
    """

    grid: Float[Array, "K 2"]
    template: Float[Array, "K C"]
    template_valid: Bool[Array, " K"]
    template_gradients: Float[Array, "K C 2"] | None
    image: Float[Array, "H W C"]
    image_valid: Bool[Array, "H W"] | None
    source: Float[Array, "D Hp Wp"]

    @property
    def n_channels(self) -> int:
        return self.template.shape[1]

    def counting(self, counts: Bool[Array, ""]) -> Problem:
        """The problem whose template pixels count only where ``counts`` (a traced bool): a
        stage that does not run, a pair with a non-finite init (a stack chunk's padding
        row) or one that needs no final pass counts no pixel, and the kernel skips it."""
        return self._replace(template_valid=self.template_valid & counts)

    def sample(self, W: Float[Array, "3 3"], interpolation: str):
        """The image at ``W @ grid``: channels (K, D - 1) and validity (K,) with the template's."""
        values, valid = self.sample_planes(W, interpolation)
        return values.T, valid

    def sample_planes(self, W: Float[Array, "3 3"], interpolation: str):
        """:meth:`sample` with the channels first: (D - 1, K) and validity (K,)."""
        values, valid = sample_planes(self.source, apply_warp(W, self.grid), interpolation)
        return values, valid & self.template_valid


def erode(valid: Bool[Array, "H W"], margin: int, beyond: bool) -> Bool[Array, "H W"]:
    """Pixels whose whole (2 margin + 1)^2 neighbourhood is valid; ``beyond`` rules the outside."""
    if margin == 0:
        return valid
    H, W = valid.shape
    p = jnp.pad(valid, margin, constant_values=beyond)
    rows = reduce(jnp.logical_and, [p[i : i + H] for i in range(2 * margin + 1)])
    return reduce(jnp.logical_and, [rows[:, j : j + W] for j in range(2 * margin + 1)])


def build_problem(
    template: Float[Array, "Ht Wt C"],
    image: Float[Array, "H W C"],
    template_mask: Bool[Array, "Ht Wt"] | None,
    image_mask: Bool[Array, "H W"] | None,
    *,
    blur_sigma: float,
    trim_blurred_border: bool = True,
    interpolation: str,
    image_gradients_needed: bool,
    template_gradients_needed: bool,
) -> Problem:
    """Prefilter both images, take the gradients a method needs, pack the image for sampling.

    Masks may be None (all valid). With ``blur_sigma > 0`` both images are blurred
    (normalised convolution inside a mask) and pixels within ``ceil(2 blur_sigma)`` of
    an image edge or a mask boundary become invalid: their blurred values mix in
    content from beyond the edge, which would bias the alignment. (The pyramid's
    coarse levels keep them, ``trim_blurred_border=False``: there the ring is a large
    share of a small template, and a coarse level only steers the next one.) Gradients come from
    the blurred images; where a mask is given, pixels whose gradient stencil leaves it
    are invalid for the methods that use those gradients.
    """
    tmask = as_mask(template_mask, template.shape[:2], "template_mask")
    imask = as_mask(image_mask, image.shape[:2], "image_mask")
    # Without a mask or a blur every pixel stays valid: the erosions below are skipped.
    trim = blur_sigma > 0 and trim_blurred_border
    t_holes, i_holes = template_mask is not None or trim, image_mask is not None or trim
    if blur_sigma > 0:
        # An absent mask blurs plainly (the same result as an all-valid one, half the work).
        t_blur_mask = None if template_mask is None else tmask
        i_blur_mask = None if image_mask is None else imask
        template = gaussian_blur(template, blur_sigma, mask=t_blur_mask)
        image = gaussian_blur(image, blur_sigma, mask=i_blur_mask)
        if trim:
            margin = math.ceil(2 * blur_sigma)
            tmask, imask = erode(tmask, margin, False), erode(imask, margin, False)
    image = jnp.where(imask[..., None], image, 0)
    channels = [image]
    if image_gradients_needed:
        channels += list(image_gradients(image))
        imask = erode(imask, 1, True) if i_holes else imask
    t_grads = None
    if template_gradients_needed:
        template = jnp.where(tmask[..., None], template, 0)
        gx, gy = image_gradients(template)
        t_grads = jnp.stack([gx, gy], axis=-1).reshape(-1, template.shape[2], 2)
        tmask = erode(tmask, 1, True) if t_holes else tmask
    C = template.shape[2]
    return Problem(
        grid=template_grid(template.shape[:2], template.dtype),
        template=template.reshape(-1, C),
        template_valid=tmask.ravel(),
        template_gradients=t_grads,
        image=image,
        image_valid=imask if i_holes else None,
        source=prepare_source(
            jnp.concatenate([jnp.moveaxis(c, -1, 0) for c in channels]), imask, interpolation
        ),
    )


def ecc(
    template: Float[Array, "Ht Wt ..."],
    image: Float[Array, "H W ..."],
    warp: Float[Array, "3 3"] | None = None,
    *,
    template_mask: Bool[Array, "Ht Wt"] | None = None,
    image_mask: Bool[Array, "H W"] | None = None,
    interpolation: str = "linear",
) -> Float[Array, ""]:
    """The enhanced correlation coefficient rho between a template and a warped image.

    Like ``cv2.computeECC``, but with an optional warp and masks on both images:
    the image is sampled at ``warp @ x`` over the template grid (identity by default)
    and rho (eq. 4) runs over the valid pixels. Colour images use per-channel means
    and sum the correlation over channels.

    Args:
        template: (Ht, Wt) or (Ht, Wt, C) template (the paper's reference I_r).
        image: (H, W) or (H, W, C) image, same channel count.
        warp: (3, 3) or (2, 3) template -> image matrix; None for the identity.
        template_mask: optional (Ht, Wt) mask of the template (non-zero = valid).
        image_mask: optional (H, W) mask of the image (non-zero = valid).
        interpolation: ``"linear"`` or ``"cubic"``.

    Returns:
        rho in [-1, 1], a scalar in the images' float dtype; NaN where undefined (no
        valid pixel, or a flat side). Differentiable with respect to both images and
        the warp.

    Examples:
        A template cut from the image at (x, y) = (200, 100) correlates perfectly with the
        image at that translation, whatever the image's gain and bias:

        >>> from skimage import data
        >>> image = data.camera().astype(np.float32)
        >>> template = image[100:164, 200:264]
        >>> W = np.array([[1.0, 0.0, 200.0], [0.0, 1.0, 100.0], [0.0, 0.0, 1.0]])
        >>> print(round(float(ej.ecc(template, 0.5 * image + 10, W)), 4))
        1.0
        >>> bool(ej.ecc(template, image) < 0.9)  # at the identity: another part of it
        True
    """
    t = as_image(template, "template")
    i = as_image(image, "image")
    check_channels(t, i)
    check_interpolation(interpolation)
    dtype = jnp.result_type(t, i)
    W = jnp.eye(3, dtype=dtype) if warp is None else as_warp(warp, "warp").astype(dtype)
    return _ecc(t.astype(dtype), i.astype(dtype), template_mask, image_mask, W, interpolation)


@partial(jax.jit, static_argnums=5)
def _ecc(template, image, template_mask, image_mask, W, interpolation):
    problem = build_problem(
        template,
        image,
        template_mask,
        image_mask,
        blur_sigma=0.0,
        interpolation=interpolation,
        image_gradients_needed=False,
        template_gradients_needed=False,
    )
    values, valid = problem.sample(W, interpolation)
    return correlation(problem.template, values, valid)


def check_channels(template: Array, image: Array) -> None:
    """ValueError unless template and image (both (H, W, C)) have the same channel count."""
    if template.shape[2] != image.shape[2]:
        raise ValueError(
            f"template and image must have the same number of channels, got "
            f"{template.shape[2]} (template) and {image.shape[2]} (image)"
        )
