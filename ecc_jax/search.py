"""Global integer-translation search by masked normalised cross-correlation (FFT).

The score of a translation ``(tx, ty)`` is the correlation coefficient rho of
:mod:`ecc_jax.objective` between the template and the image shifted by it, over the
*overlap* ``V``: the template pixels ``(x, y)`` inside ``template_mask`` whose image
pixel ``(x + tx, y + ty)`` lies inside the image and inside ``image_mask``. This is the
library's warp convention for the translation warp: template pixel ``(x, y)`` maps to
image pixel ``(x + tx, y + ty)``, so a template cut as ``image[ty:ty + Ht, tx:tx + Wt]``
scores 1 at ``(tx, ty)``. For colour, means are per channel over ``V``, the numerator
sums over channels and the denominator is ``sqrt(sum_c var_t * sum_c var_i)``, as rho.

All translations with any overlap, ``tx`` in ``[-(Wt - 1), W - 1]`` and ``ty`` in
``[-(Ht - 1), H - 1]``, are scored at once with FFTs. Each statistic over ``V`` is a
cross-correlation of masked planes (Padfield, "Masked Object Registration in the
Fourier Domain", IEEE TIP 21(5), 2012, doi:10.1109/TIP.2011.2181402): with ``m`` the
masks and ``*`` the cross-correlation ``(a * b)(s) = sum_p a(p) b(p + s)``,

    n = m_t * m_i,    S_t,c = (m_t T_c) * m_i,    S_i,c = m_t * (m_i I_c),
    S_tt = (m_t sum_c T_c^2) * m_i,    S_ii = m_t * (m_i sum_c I_c^2),
    S_ti = sum_c (m_t T_c) * (m_i I_c),

    rho = (S_ti - sum_c S_t,c S_i,c / n) / sqrt((S_tt - sum_c S_t,c^2 / n)
                                                (S_ii - sum_c S_i,c^2 / n)).

Everything is static-shaped and branch-free on values: the functions work under
``jax.jit`` and ``jax.vmap``. Shapes: template (Ht, Wt[, C]), image (H, W[, C]).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .objective import check_channels
from .sampling import as_image, as_mask

__all__ = ["masked_ncc", "search_translation"]

MIN_OVERLAP = 0.5  # default: fraction of the template's valid pixels that must overlap
VARIANCE_FLOOR = 100  # flat-side threshold, in units of eps * sqrt(n_t n_i) (see _masked_ncc)


def masked_ncc(
    template: Float[Array, "Ht Wt ..."],
    image: Float[Array, "H W ..."],
    template_mask: Bool[Array, "Ht Wt"] | None = None,
    image_mask: Bool[Array, "H W"] | None = None,
    *,
    min_overlap: float = MIN_OVERLAP,
) -> Float[Array, "Hs Ws"]:
    """The masked NCC score of every integer translation with some overlap.

    Args:
        template: (Ht, Wt) or (Ht, Wt, C) template.
        image: (H, W) or (H, W, C) image, same channel count.
        template_mask: optional (Ht, Wt) mask of the template (non-zero = valid).
        image_mask: optional (H, W) mask of the image (non-zero = valid).
        min_overlap: (a Python float in [0, 1]) the fewest overlapping pixels a
            translation may have, as a fraction of the template's valid pixels; at
            least 2 pixels are always required. Over a small overlap a few pixels
            correlate close to +-1 by chance, so without such a floor the search returns
            spurious shifts at the border. The default 0.5 still lets half the template
            leave the image (or fall on masked pixels), enough for an initial guess.

    Returns:
        scores, shape (H + Ht - 1, W + Wt - 1), in the images' float dtype:
        ``scores[ty + Ht - 1, tx + Wt - 1]`` is rho at translation (tx, ty) (pixels),
        in [-1, 1] up to rounding, or ``-inf`` where the overlap is below
        ``min_overlap`` or either side is flat over it. Flat means a summed variance
        below ``100 eps sqrt(n_t n_i)`` (``n_t``, ``n_i``: the valid pixel counts; each
        side scaled to unit variance over its valid pixels), above the FFT's rounding
        of that variance. In float32 this rules out overlaps whose
        standard deviation is below about 0.7% of the side's global one (a 128 px
        template in a 512 px image) to 2% (a 16 px template); in float64 below 1e-6 of
        it: only truly flat ones.

    Examples:
        >>> from skimage import data
        >>> image = data.camera()[::4, ::4].astype(np.float32)  # (128, 128)
        >>> template = image[20:52, 30:62]  # (32, 32), cut at (tx, ty) = (30, 20)
        >>> scores = ej.masked_ncc(template, image)
        >>> scores.shape
        (159, 159)
        >>> print(round(float(scores[20 + 31, 30 + 31]), 3))
        1.0
    """
    return _masked_ncc(*_check(template, image, template_mask, image_mask, min_overlap))


def search_translation(
    template: Float[Array, "Ht Wt ..."],
    image: Float[Array, "H W ..."],
    template_mask: Bool[Array, "Ht Wt"] | None = None,
    image_mask: Bool[Array, "H W"] | None = None,
    *,
    min_overlap: float = MIN_OVERLAP,
) -> tuple[Float[Array, " 2"], Float[Array, ""]]:
    """The integer translation (tx, ty) with the highest masked NCC score, and that score.

    Ties go to the smallest ``ty``, then ``tx``.

    Args:
        template: (Ht, Wt) or (Ht, Wt, C) template.
        image: (H, W) or (H, W, C) image, same channel count.
        template_mask: optional (Ht, Wt) mask of the template (non-zero = valid).
        image_mask: optional (H, W) mask of the image (non-zero = valid).
        min_overlap: the fewest overlapping pixels, as a fraction of the template's
            valid pixels (see :func:`masked_ncc`).

    Returns:
        ``(translation, score)``: translation (2,) float array (tx, ty) in pixels
        (template pixel (x, y) -> image pixel (x + tx, y + ty); the translation warp
        is ``[[1, 0, tx], [0, 1, ty]]``) and the score, a scalar in [-1, 1]. Where no
        translation is admissible (e.g. a flat template) the score is ``-inf`` and the
        translation (0, 0).

    Examples:
        >>> from skimage import data
        >>> image = data.camera()[::4, ::4].astype(np.float32)  # (128, 128)
        >>> shift, score = ej.search_translation(image[20:52, 30:62], image)
        >>> print(shift, round(float(score), 3))
        [30. 20.] 1.0
    """
    return best_translation(*_check(template, image, template_mask, image_mask, min_overlap))


# ----------------------------------------------------------------------------- internals
def _check(template, image, template_mask, image_mask, min_overlap):
    """Validate and convert (errors name the argument); both images in their common dtype."""
    t = as_image(template, "template")
    i = as_image(image, "image")
    check_channels(t, i)
    dtype = jnp.result_type(t, i)
    tmask = as_mask(template_mask, t.shape[:2], "template_mask")
    imask = as_mask(image_mask, i.shape[:2], "image_mask")
    if not 0.0 <= float(min_overlap) <= 1.0:
        raise ValueError(f"min_overlap must be in [0, 1], got {min_overlap!r}")
    return t.astype(dtype), i.astype(dtype), tmask, imask, jnp.asarray(min_overlap, dtype)


@jax.jit
def best_translation(
    template: Float[Array, "Ht Wt C"],
    image: Float[Array, "H W C"],
    template_mask: Bool[Array, "Ht Wt"],
    image_mask: Bool[Array, "H W"],
    min_overlap: Float[Array, ""],
) -> tuple[Float[Array, " 2"], Float[Array, ""]]:
    """:func:`search_translation` on converted arrays: images (H, W, C), boolean masks."""
    scores = _masked_ncc(template, image, template_mask, image_mask, min_overlap)
    row, col = jnp.unravel_index(jnp.argmax(scores), scores.shape)
    score = scores[row, col]
    Ht, Wt = template.shape[:2]
    translation = jnp.stack([col - (Wt - 1), row - (Ht - 1)]).astype(scores.dtype)
    return jnp.where(score > -jnp.inf, translation, 0), score


@jax.jit
def _masked_ncc(template, image, template_mask, image_mask, min_overlap):
    (Ht, Wt), (H, W) = template.shape[:2], image.shape[:2]
    C = template.shape[2]
    size = (_fft_size(H + Ht - 1), _fft_size(W + Wt - 1))
    t_planes, n_t = _planes(template, template_mask)
    i_planes, n_i = _planes(image, image_mask)
    # Correlation = convolution with the flipped template: "full" index k = s + (Ht - 1).
    ft = jnp.fft.rfft2(t_planes[:, ::-1, ::-1], s=size)
    fi = jnp.fft.rfft2(i_planes, s=size)
    (ft_m, ft_x, ft_q), (fi_m, fi_x, fi_q) = _split(ft, C), _split(fi, C)
    ft_xi = jnp.sum(ft_x * fi_x, axis=0, keepdims=True)  # sum over channels, in Fourier space
    spectra = jnp.concatenate(
        [ft_m * fi_m, ft_x * fi_m, ft_m * fi_x, ft_q * fi_m, ft_m * fi_q, ft_xi]
    )
    sums = jnp.fft.irfft2(spectra, s=size)[:, : H + Ht - 1, : W + Wt - 1]
    n = jnp.round(sums[0])  # an integer count: rounding removes the FFT's error
    s_t, s_i = sums[1 : C + 1], sums[C + 1 : 2 * C + 1]
    s_tt, s_ii, s_ti = sums[-3], sums[-2], sums[-1]
    inv_n = 1 / jnp.maximum(n, 1)
    var_t = s_tt - jnp.sum(s_t * s_t, axis=0) * inv_n
    var_i = s_ii - jnp.sum(s_i * s_i, axis=0) * inv_n
    cov = s_ti - jnp.sum(s_t * s_i, axis=0) * inv_n
    # FFT rounding in a sum is ~ eps ||a||_2 ||b||_2 ~ eps sqrt(n_t n_i) for unit-scale planes
    # (measured: up to 7 eps sqrt(n_t n_i) on skimage images); the floor keeps a 15x margin.
    floor = VARIANCE_FLOOR * jnp.finfo(sums.dtype).eps * jnp.sqrt(n_t * n_i)
    ok = (n >= jnp.maximum(min_overlap * n_t, 2)) & (var_t > floor) & (var_i > floor)
    scores = cov / jnp.sqrt(jnp.where(ok, var_t * var_i, 1))
    return jnp.where(ok & jnp.isfinite(scores), scores, -jnp.inf)


def _planes(x: Float[Array, "H W C"], valid: Bool[Array, "H W"]):
    """The planes [m, m x_c (C), m sum_c x_c^2] (C + 2, H, W) and the valid count.

    ``x`` is first centred per channel and scaled to unit mean square over its valid
    pixels: rho is unchanged (it is invariant to a per-channel offset and a common
    gain), and the sums of squares no longer carry the mean^2 term that would cancel
    catastrophically in float32.
    """
    m = valid.astype(x.dtype)
    n = jnp.sum(m)
    mean = jnp.sum(x * m[..., None], axis=(0, 1)) / jnp.maximum(n, 1)
    x = jnp.where(valid[..., None], x - mean, 0)
    power = jnp.sum(x * x) / jnp.maximum(n, 1)
    x = x / jnp.sqrt(jnp.where(power > 0, power, 1))
    channels = jnp.moveaxis(x, -1, 0)
    return jnp.concatenate([m[None], channels, jnp.sum(x * x, axis=-1)[None]]), n


def _split(planes, C: int):
    """The mask, channel (C) and sum-of-squares parts of a :func:`_planes` stack."""
    return planes[:1], planes[1 : C + 1], planes[C + 1 :]


def _fft_size(n: int) -> int:
    """The smallest 5-smooth integer (a product of 2, 3 and 5) >= n: a fast FFT length."""
    while True:
        m = n
        for p in (2, 3, 5):
            while m % p == 0:
                m //= p
        if m == 1:
            return n
        n += 1
