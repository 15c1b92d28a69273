"""Non-rigid alignment by patches: :func:`align_patches`, :func:`patch_field` and their result.

Piecewise ECC, after the piecewise-rigid registration of NoRMCorre (Pnevmatikakis &
Giovannucci 2017, doi:10.1016/j.jneumeth.2017.07.031) and suite2p's block registration,
with ECC (gain- and bias-invariant, masked, sub-pixel, any motion model) in place of FFT
cross-correlation:

1. one global alignment of the whole template (:func:`ecc_jax.align`, ``global_motion``);
2. a grid of ``gy x gx`` overlapping patches cut from the template, each aligned by ECC
   (its own motion model) to the image resampled once through the global warp, so that
   each refines the global warp; all patches in one ``jax.vmap`` call;
3. a patch that fails (status not ok, or rho below ``min_rho``) takes the mean of its
   good neighbours' displacements, or the global warp's if it has none (``fallback``);
4. the displacement of every patch centre, less the global warp's there, is interpolated
   bicubically over the grid of centres; the global warp's own displacement is added
   back exactly: :func:`patch_field`.

The field's convention (fixed): ``field[y, x] = (dx, dy)`` maps the template pixel
``(x, y)`` to the image point ``(x + dx, y + dy)`` (the warp's direction), the whole
displacement including the global warp and ``init``; the aligned image is
``ej.warp_field(image, field)``.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .align import DEFAULTS, align
from .checks import check_grid, check_init, check_static
from .matrices import apply_warp, as_matrix3
from .objective import check_channels
from .results import Alignment, Status
from .sampling import as_image, prepare_source, sample_source, template_grid
from .warps import MOTIONS

__all__ = [
    "PATCH_ALIGN_DEFAULTS",
    "PATCH_DEFAULTS",
    "PatchAlignment",
    "align_patches",
    "patch_centres",
    "patch_field",
]

PATCH_DEFAULTS = {"grid": (4, 4), "overlap": 0.5, "motion": "translation", "min_rho": 0.5}
"""The defaults of :func:`align_patches`' patch options (``align_stack(patches=...)`` too).

Examples:
    >>> from ecc_jax.patches import PATCH_DEFAULTS
    >>> PATCH_DEFAULTS["grid"], PATCH_DEFAULTS["motion"]
    ((4, 4), 'translation')
"""

PATCH_ALIGN_DEFAULTS = {"levels": 1}
"""align's options for the patches that differ from its defaults (``patch_options`` and
``**options`` override them): one pyramid level, since every patch starts from the global
warp (measured: as accurate, and coarse levels mislead on periodic textures).

Examples:
    >>> from ecc_jax.patches import PATCH_ALIGN_DEFAULTS
    >>> PATCH_ALIGN_DEFAULTS
    {'levels': 1}
"""


class PatchAlignment(eqx.Module):
    """Result of :func:`ecc_jax.align_patches`: a pytree, batched by ``jax.vmap`` like any other.

    Float fields have the images' float dtype; under ``jax.vmap`` every field gains a
    leading batch axis. The patch grid is (gy, gx), row-major: patch ``[i, j]`` is the
    i-th from the top, the j-th from the left.

    Attributes:
        global_: the :class:`~ecc_jax.Alignment` of the whole template (``global_motion``).
        warps: (gy, gx, 3, 3) each patch's warp in *template* coordinates (template
            (x, y, 1) -> image), after the fallback (a fallen-back patch holds the global
            warp moved by its neighbours' mean residual displacement).
        rho: (gy, gx) each patch's rho, as aligned (before the fallback).
        status: (gy, gx) int32 each patch's :class:`~ecc_jax.Status`, as aligned.
        fallback: (gy, gx) bool, True where the patch failed (status not ok, or rho below
            ``min_rho``, or a non-finite warp) and took its neighbours' or the global warp.
        centres: (gy, gx, 2) the patch centres (x, y) on the template grid, in pixels.
        displacements: (gy, gx, 2) ``warps[i, j](centre) - centre``, (dx, dy) in pixels.
        field: (H, W, 2) the dense displacement ``(dx, dy)`` of every template pixel
            (:func:`ecc_jax.patch_field`): template (x, y) -> image (x + dx, y + dy).

    Examples:
        >>> from ecc_jax.synthetic import nonrigid_pair
        >>> template, image, true = nonrigid_pair(128)
        >>> res = ej.align_patches(template, image, grid=(3, 3))
        >>> res.warps.shape, res.centres.shape, res.field.shape
        ((3, 3, 3, 3), (3, 3, 2), (128, 128, 2))
        >>> print(res.status, bool(res.fallback.any()))
        [[0 0 0]
         [0 0 0]
         [0 0 0]] False
    """

    global_: Alignment
    warps: Float[Array, "gy gx 3 3"]
    rho: Float[Array, "gy gx"]
    status: Int[Array, "gy gx"]
    fallback: Bool[Array, "gy gx"]
    centres: Float[Array, "gy gx 2"]
    displacements: Float[Array, "gy gx 2"]
    field: Float[Array, "H W 2"]


def align_patches(
    template,
    image,
    *,
    grid: tuple[int, int] = PATCH_DEFAULTS["grid"],
    overlap: float = PATCH_DEFAULTS["overlap"],
    motion: str = PATCH_DEFAULTS["motion"],
    global_motion: str = DEFAULTS["motion"],
    init=None,
    min_rho: float = PATCH_DEFAULTS["min_rho"],
    template_mask=None,
    image_mask=None,
    patch_options: dict | None = None,
    **options,
) -> PatchAlignment:
    """Non-rigid alignment: a global ECC alignment, then one ECC alignment per patch.

    1. The whole template is aligned (:func:`ecc_jax.align` with ``global_motion``,
       ``init`` and ``options``) to the global warp G (``init``, or the identity, where
       it fails: ``global_.status`` says so).
    2. The template is cut into a (gy, gx) grid of equal patches (see
       :func:`patch_centres`: side ``ceil(H / gy * (1 + overlap))``, evenly spaced from
       the first row to the last). The image is resampled once through G (cubic, with
       validity) onto the template grid grown by a margin of a quarter patch; each patch
       is aligned by ECC (``motion``) to that from its own place, all patches in one
       ``jax.vmap`` call. So every patch refines G by its own model (a translation patch
       keeps G's rotation), and its warp in template coordinates is ``G @ (patch warp)``.
    3. Fallback: a patch whose status is not ok (:meth:`ecc_jax.Status.ok`: e.g. a flat
       patch is DEGENERATE), whose rho is below ``min_rho`` or whose warp is not finite,
       takes the mean residual displacement (displacement less G's, at the centres) of
       its good 8-neighbours, or G's if none is good. It is reported in ``fallback``; its
       ``status`` and ``rho`` are kept.
    4. The dense field (:func:`patch_field`): G's displacement at every pixel, plus the
       patches' residual displacements at their centres interpolated by separable
       bicubic (Keys, a = -0.5) convolution over the grid of centres.

    The result is a pytree: ``jax.jit``, ``jax.vmap`` (frames) and gradients (the
    implicit adjoint of every alignment, as :func:`ecc_jax.align`) work through it.

    Args:
        template: (H, W) or (H, W, C) reference image (its grid is the field's).
        image: (H', W') or (H', W', C) image, same channel count; may be larger.
        grid: (gy, gx) patches down and across (each >= 1).
        overlap: how much wider a patch is than its grid cell (>= 0): a patch is
            ``ceil(H / gy * (1 + overlap))`` rows by ``ceil(W / gx * (1 + overlap))``
            columns (at most the template's), so neighbours share about ``overlap / 2`` of
            a cell on each side.
        motion: each patch's motion model (``"translation"``, ``"euclidean"``,
            ``"affine"``, ...), as :func:`ecc_jax.align`'s.
        global_motion: the global alignment's motion model (default ``"affine"``).
        init: the global alignment's start: a (3, 3) / (2, 3) warp, None (the identity)
            or ``"search"``, as :func:`ecc_jax.align`'s.
        min_rho: a patch with a lower rho falls back (in [-1, 1]; -1 for never).
        template_mask: optional (H, W) mask of the template (cut into the patches' masks).
        image_mask: optional (H', W') mask of the image's valid pixels.
        patch_options: optional dict of :func:`ecc_jax.align` options for the patch
            alignments only, over ``**options`` and :data:`PATCH_ALIGN_DEFAULTS`
            (``{"levels": 1}``: the patches start from the global warp).
        **options: the other options of :func:`ecc_jax.align` (``method``, ``max_iters``,
            ``tol``, ``levels``, ``blur_sigma``, ``interpolation``, ...), for the global
            and the patch alignments alike (``levels="auto"`` follows each template's size).

    Returns:
        A :class:`PatchAlignment`: ``global_``, ``warps``, ``rho``, ``status``,
        ``fallback``, ``centres``, ``displacements`` and ``field`` (H, W, 2).

    Raises:
        TypeError, ValueError: for bad arguments, as :func:`ecc_jax.align`, naming them.

    Examples:
        >>> from ecc_jax.synthetic import nonrigid_pair
        >>> template, image, true = nonrigid_pair(128)  # true: (128, 128, 2), template -> image
        >>> res = ej.align_patches(template, image, grid=(3, 3))
        >>> res.field.shape, bool(res.fallback.any())
        ((128, 128, 2), False)
        >>> error = np.linalg.norm(np.asarray(res.field) - true, axis=-1)[24:-24, 24:-24]
        >>> bool(np.sqrt(np.mean(error**2)) < 0.5)  # px RMS inside (the global warp's: 0.7)
        True
        >>> aligned = ej.warp_field(image, res.field)  # the image on the template grid
    """
    t = as_image(template, "template")
    i = as_image(image, "image")
    check_channels(t, i)
    starts, size = patch_boxes(t.shape[:2], grid, overlap)
    if motion not in MOTIONS or global_motion not in MOTIONS:
        bad = ("motion", motion) if motion not in MOTIONS else ("global_motion", global_motion)
        raise ValueError(f"{bad[0]} must be one of {sorted(MOTIONS)}, got {bad[1]!r}")
    min_rho = float(min_rho)
    patch_options = {**PATCH_ALIGN_DEFAULTS, **options, **(patch_options or {})}
    for name, value in {**options, **patch_options}.items():
        check_static(value, name, traced_arrays=True)
        if name in ("history", "motion", "init", "template_mask", "image_mask"):
            raise TypeError(f"align_patches takes {name}= as its own argument, not in options")
    checked = check_init(init)  # None, "search" or a (3, 3) warp
    start = None if checked is None or isinstance(checked, str) else checked
    static = dict(
        starts=starts,
        size=size,
        motion=motion,
        global_motion=global_motion,
        search=isinstance(checked, str),
        options=tuple(sorted(options.items())),
        patch_options=tuple(sorted(patch_options.items())),
    )
    arrays = dict(
        template=t,
        image=i,
        init=start,
        min_rho=min_rho,
        template_mask=template_mask,
        image_mask=image_mask,
    )
    return _align_patches(arrays, **static)


def patch_boxes(
    shape: tuple[int, int], grid, overlap: float
) -> tuple[tuple[tuple[int, ...], tuple[int, ...]], tuple[int, int]]:
    """The patches' top-left corners ((y0, ...), (x0, ...)) and their size (ph, pw), in pixels.

    Checks ``grid`` and ``overlap`` (ValueError naming them).
    """
    gy, gx = check_grid(grid)
    if not isinstance(overlap, int | float) or not overlap >= 0:
        raise ValueError(f"overlap must be a number >= 0, got {overlap!r}")
    H, W = shape
    sizes = [min(n, math.ceil(n / g * (1 + overlap))) for n, g in ((H, gy), (W, gx))]
    if min(sizes) < 8:
        raise ValueError(f"patches of {sizes[0]}x{sizes[1]} px are too small (grid {grid!r})")
    starts = tuple(
        tuple(int(v) for v in np.round(np.linspace(0, n - s, g)))
        for n, s, g in ((H, sizes[0], gy), (W, sizes[1], gx))
    )
    return starts, (sizes[0], sizes[1])


def patch_centres(shape: tuple[int, int], grid, overlap: float = PATCH_DEFAULTS["overlap"]):
    """The centres (x, y) of :func:`align_patches`' patches on a template of ``shape``.

    Patch ``[i, j]`` is ``ph = min(H, ceil(H / gy * (1 + overlap)))`` rows by
    ``pw = min(W, ceil(W / gx * (1 + overlap)))`` columns, its top-left pixel at
    ``(x0_j, y0_i)``, ``y0_i = round(i (H - ph) / (gy - 1))`` (0 for gy = 1), likewise x0;
    its centre is ``(x0_j + (pw - 1) / 2, y0_i + (ph - 1) / 2)``.

    Args:
        shape: (H, W) of the template grid, in pixels.
        grid: (gy, gx) patches down and across.
        overlap: as :func:`align_patches`' (>= 0).

    Returns:
        (gy, gx, 2) float64 numpy array of (x, y) centres, in pixels.

    Examples:
        >>> from ecc_jax.patches import patch_centres
        >>> patch_centres((512, 512), (4, 4))[0, :, 0]  # x of the top row: 192 px patches
        array([ 95.5, 202.5, 309.5, 415.5])
    """
    return patch_centres_of(*patch_boxes(tuple(shape), grid, overlap))


def patch_field(global_warp, warps, centres, shape: tuple[int, int]) -> Float[Array, "H W 2"]:
    """The dense displacement field (H, W, 2) of a global warp and patch warps.

    ``field(p) = G(p) - p + sum_ij wy_i(y) wx_j(x) r_ij``, for a template pixel
    ``p = (x, y)``: G's displacement, exact everywhere (a global rotation is not
    flattened near the borders), plus the residuals ``r_ij = W_ij(c_ij) - G(c_ij)`` of the
    patch warps at their centres c_ij, interpolated by separable cubic convolution
    (Keys 1981, a = -0.5, the kernel of :func:`ecc_jax.warp_image`'s ``"cubic"``) over the
    grid of centres. A pixel's fractional grid index (row i, column j) is piecewise linear
    in its coordinate between centres; the samples beyond the grid are extrapolated
    linearly (``r_-1 = 2 r_0 - r_1``), and beyond the outermost centres the residual is
    held constant. On the centres the field interpolates: ``field(c_ij) = W_ij(c_ij) -
    c_ij``. A patch's rotation or scale (motion other than translation) enters only
    through its centre's displacement.

    Args:
        global_warp: (3, 3) or (2, 3) warp G, template -> image.
        warps: (gy, gx, 3, 3) patch warps in template coordinates (template -> image), as
            ``warps`` of :class:`PatchAlignment`.
        centres: (gy, gx, 2) their centres (x, y) in pixels (:func:`patch_centres`),
            concrete (numpy): the weights are computed on the host.
        shape: (H, W) of the template grid.

    Returns:
        (H, W, 2) displacements (dx, dy) in pixels, in the warps' dtype.

    Examples:
        A patch grid that agrees with the global warp adds nothing to it:

        >>> from ecc_jax.patches import patch_centres, patch_field
        >>> G = np.array([[1.0, 0.0, 2.0], [0.0, 1.0, -1.0], [0.0, 0.0, 1.0]])
        >>> centres = patch_centres((32, 48), (2, 3))
        >>> field = patch_field(G, np.broadcast_to(G, (2, 3, 3, 3)), centres, (32, 48))
        >>> field.shape, np.asarray(field[5, 7]).tolist()
        ((32, 48, 2), [2.0, -1.0])
    """
    H, W = (int(s) for s in shape)
    centres = np.asarray(centres, dtype=np.float64)
    G = as_matrix3(jnp.asarray(global_warp))
    warps = jnp.asarray(warps)
    dtype = jnp.result_type(G.dtype, warps.dtype)
    G, warps = G.astype(dtype), warps.astype(dtype)
    gy, gx = centres.shape[:2]
    c = jnp.asarray(centres.reshape(-1, 2), dtype)
    mapped = jax.vmap(lambda w, p: apply_warp(w, p[None])[0])(warps.reshape(-1, 3, 3), c)
    residual = (mapped - apply_warp(G, c)).reshape(gy, gx, 2)
    wy = jnp.asarray(_cubic_weights(np.arange(H), centres[:, 0, 1]), dtype)  # (H, gy)
    wx = jnp.asarray(_cubic_weights(np.arange(W), centres[0, :, 0]), dtype)  # (W, gx)
    smooth = jnp.einsum("yi,ijc,xj->yxc", wy, residual, wx, precision="highest")
    grid = template_grid((H, W), dtype)
    return (apply_warp(G, grid) - grid).reshape(H, W, 2) + smooth


def _cubic_weights(coords: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(n, g) weights of the g samples at ``centres`` (increasing) for each coordinate.

    Keys cubic convolution in the fractional index u (piecewise linear in the coordinate),
    on the samples extended linearly by one on each side; beyond the outermost centres,
    linear extrapolation from the two outermost samples.
    """
    g = len(centres)
    if g == 1:
        return np.ones((len(coords), 1))
    u = np.interp(coords, centres, np.arange(g, dtype=float))
    below, above = coords < centres[0], coords > centres[-1]
    u[below] = (coords[below] - centres[0]) / (centres[1] - centres[0])
    u[above] = g - 1 + (coords[above] - centres[-1]) / (centres[-1] - centres[-2])
    extend = np.zeros((g + 2, g))  # extended samples (index -1 .. g) from the g samples
    extend[1:-1] = np.eye(g)
    extend[0, :2] = (2, -1)
    extend[-1, -2:] = (-1, 2)
    first = np.clip(np.floor(u), 0, g - 2).astype(int)
    t = np.clip(u - first, 0, 1)
    kernel = np.zeros((len(coords), g + 2))
    rows = np.arange(len(coords))
    a = -0.5
    for k, d in zip(range(-1, 3), (1 + t, t, 1 - t, 2 - t), strict=True):
        near = ((a + 2) * d - (a + 3)) * d * d + 1
        far = ((a * d - 5 * a) * d + 8 * a) * d - 4 * a
        kernel[rows, first + k + 1] += np.where(d <= 1, near, far)
    weights = kernel @ extend
    # beyond the outermost centres: the line through the two outermost samples
    for mask, (i, j), s in ((below, (0, 1), u), (above, (g - 1, g - 2), g - 1 - u)):
        weights[mask] = 0
        weights[mask, i], weights[mask, j] = 1 - s[mask], s[mask]
    return weights


@eqx.filter_jit
def _align_patches(
    arrays: dict, *, starts, size, motion, global_motion, search, options, patch_options
):
    """The whole of :func:`align_patches`, compiled once per static configuration."""
    return patches_core(
        **arrays,
        starts=starts,
        size=size,
        motion=motion,
        global_motion=global_motion,
        search=search,
        options=dict(options),
        patch_options=dict(patch_options),
    )


def patches_core(
    template,
    image,
    init,
    min_rho,
    template_mask,
    image_mask,
    *,
    starts,
    size,
    motion,
    global_motion,
    search,
    options: dict,
    patch_options: dict,
) -> PatchAlignment:
    """:func:`align_patches` on checked (H, W, C) images (traceable; ``init`` None or a warp)."""
    dtype = jnp.result_type(template.dtype, image.dtype)
    (ys, xs), (ph, pw) = starts, size
    W0 = jnp.eye(3, dtype=dtype) if init is None else jnp.asarray(init, dtype)
    masks = {"template_mask": template_mask, "image_mask": image_mask}
    global_ = align(
        template,
        image,
        motion=global_motion,
        init="search" if search else W0,
        **masks,
        **options,
    )
    G = jnp.where(Status.ok(global_.status), global_.warp, W0).astype(dtype)

    # The image on the template grid (with a margin) seen through G: each patch then
    # refines G by its own motion, W_ij = G @ M^-1 @ W_p @ T_ij^-1, whatever the models.
    margin = max(ph, pw) // 4
    H, W = template.shape[:2]
    M = jnp.asarray([[1.0, 0.0, -margin], [0.0, 1.0, -margin], [0.0, 0.0, 1.0]], dtype)
    points = apply_warp(G @ M, template_grid((H + 2 * margin, W + 2 * margin), dtype))
    mask = jnp.ones(image.shape[:2], bool) if image_mask is None else image_mask
    planes = jnp.moveaxis(image, -1, 0)
    values, valid = sample_source(prepare_source(planes, mask, "cubic"), points, "cubic")
    seen = values.reshape(H + 2 * margin, W + 2 * margin, -1)
    seen_mask = valid.reshape(seen.shape[:2])

    corners = [(y, x) for y in ys for x in xs]
    patches = jnp.stack([template[y : y + ph, x : x + pw] for y, x in corners])
    offsets = jnp.asarray(
        [[[1.0, 0.0, x], [0.0, 1.0, y], [0.0, 0.0, 1.0]] for y, x in corners], dtype
    )
    batched = {"template": patches, "init": jnp.linalg.inv(M) @ offsets}
    if template_mask is not None:
        tm = jnp.asarray(template_mask)
        batched["template_mask"] = jnp.stack([tm[y : y + ph, x : x + pw] for y, x in corners])

    def one(patch):
        return align(image=seen, image_mask=seen_mask, motion=motion, **patch, **patch_options)

    res = jax.vmap(one)(batched)
    warps = G @ M @ res.warp @ jnp.linalg.inv(offsets)
    gy, gx = len(ys), len(xs)
    warps = warps.reshape(gy, gx, 3, 3)
    rho, status = res.rho.reshape(gy, gx), res.status.reshape(gy, gx)

    centres = patch_centres_of(starts, size)
    c = jnp.asarray(centres.reshape(-1, 2), dtype)
    mapped = jax.vmap(lambda w, p: apply_warp(w, p[None])[0])(warps.reshape(-1, 3, 3), c)
    residual = (mapped - apply_warp(G, c)).reshape(gy, gx, 2)
    good = Status.ok(status) & (rho >= min_rho) & jnp.all(jnp.isfinite(residual), axis=-1)
    residual, warps = _fall_back(good, residual, warps, G)
    field = patch_field(G, warps, centres, template.shape[:2])
    displacements = residual + (apply_warp(G, c) - c).reshape(gy, gx, 2)
    return PatchAlignment(
        global_=global_,
        warps=warps,
        rho=rho,
        status=status,
        fallback=~good,
        centres=jnp.asarray(centres, dtype),
        displacements=displacements,
        field=field,
    )


def patch_centres_of(starts, size) -> np.ndarray:
    """(gy, gx, 2) centres (x, y) of the patches with these top-left corners and size."""
    (ys, xs), (ph, pw) = starts, size
    cy = np.asarray(ys, float) + (ph - 1) / 2
    cx = np.asarray(xs, float) + (pw - 1) / 2
    return np.stack(np.broadcast_arrays(cx[None, :], cy[:, None]), axis=-1)


def _fall_back(good, residual, warps, G):
    """Replace the bad patches' residuals by the mean of their good 8-neighbours' (zero, i.e.
    the global warp, if none), and their warps by G moved by that residual."""
    weights = good.astype(residual.dtype)
    r = jnp.where(good[..., None], residual, 0)
    pad = ((1, 1), (1, 1))
    wp, rp = jnp.pad(weights, pad), jnp.pad(r, pad + ((0, 0),))
    gy, gx = good.shape
    count = sum(wp[a : a + gy, b : b + gx] for a in range(3) for b in range(3))
    total = sum(rp[a : a + gy, b : b + gx] for a in range(3) for b in range(3))
    mean = jnp.where(count[..., None] > 0, total / jnp.maximum(count, 1)[..., None], 0)
    residual = jnp.where(good[..., None], residual, mean)
    shift = jnp.zeros(good.shape + (3, 3), residual.dtype).at[..., :2, 2].set(residual)
    moved = (jnp.eye(3, dtype=residual.dtype) + shift) @ G
    warps = jnp.where(good[..., None, None], warps, moved)
    return residual, warps
