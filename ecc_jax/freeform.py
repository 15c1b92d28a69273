"""Non-rigid alignment by a B-spline free-form deformation under ECC: :func:`align_freeform`.

The motion is :mod:`ecc_jax.bspline`'s dense point map, template ``p -> p + d(p)`` with
``d`` a cubic B-spline of ``(gy + 3, gx + 3)`` control displacements. It is linear in
them, so each iteration is FA-ECC's closed-form step (Theorem I, eqs. 16-18), with the
Jacobian ``dI_w(p) / dc[i, j] = By_i(y) Bx_j(x) grad I(p + d(p))``: sparse (each pixel
moves with 4x4 nodes) and separable, so every sum of a step is a pair of small matrix
products ``By^T X Bx`` instead of a pass over an (H W) x (2 ny nx) matrix.

* ``G^T a`` and ``G^T b`` use the image gradients at the warped points, so a fixed point is
  a stationary point of the correlation itself: at ``dp = 0`` Theorem I's ``lambda`` is
  ``||b||^2 / a^T b`` whatever the Hessian, and ``G^T (lambda a - b) = 0`` is
  ``d rho / dc = 0``.
* The Hessian ``G^T G`` is the template's (its gradients in place of the warped image's,
  scaled by the two images' variance ratio, plus ``1e-3`` of its mean diagonal), computed
  once per template and level. It sets only the rate of convergence, and a stack's frames
  share it.

Coarse to fine: ``levels`` pyramid levels, the same nodes at every level (spacing and
displacements halved per level); the images are prefiltered by a Gaussian of
``blur_sigma`` px first (measured: pixel-scale texture needs it, smooth scenes lose
nothing, ``RESULTS.md``, issue 29). A level stops when the RMS over the template of the
field's change falls below ``tol`` (px of the finest level).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .bspline import affine_control, bending_energy, bspline_basis, bspline_field, field_of
from .checks import check_grid, check_int, check_mask, check_nonnegative
from .methods.base import SpdSolver, step_status
from .methods.ecc import ecc_perturbation
from .objective import check_channels, correlation_of_sums, no_variance
from .results import RUNNING, Status
from .sampling import (
    as_image,
    as_numeric,
    cast,
    check_image,
    float_dtype,
    gaussian_blur,
    pyramid_down,
)

__all__ = ["FREEFORM_DEFAULTS", "FreeformAlignment", "align_freeform", "align_freeform_batch"]

FREEFORM_DEFAULTS = {
    "grid": (4, 4),
    "levels": "auto",
    "blur_sigma": 0.8,
    "max_iters": 30,
    "smoothness": 0.003,
}
"""The defaults of :func:`align_freeform` (``tol`` is ``FREEFORM_TOL``), measured in
``RESULTS.md`` (issue 29) on pixel-scale texture and natural scenes.

Examples:
    >>> from ecc_jax.freeform import FREEFORM_DEFAULTS
    >>> FREEFORM_DEFAULTS["grid"], FREEFORM_DEFAULTS["blur_sigma"]
    ((4, 4), 0.8)
"""
FREEFORM_TOL = 0.03  # px RMS of the field's change over the template, at the finest level
AUTO_COARSEST_SIDE = 100  # levels="auto": halve while the coarsest side keeps this many px
COARSE_TOL_FACTOR = 2  # a coarse level only has to land in the next level's basin
HESSIAN_DAMPING = 1e-4  # of the mean diagonal: nodes that no valid pixel sees stay put


class FreeformAlignment(eqx.Module):
    """Result of :func:`ecc_jax.align_freeform`: a pytree (``jax.jit``, ``jax.vmap``).

    Attributes:
        control: (gy + 3, gx + 3, 2) control displacements (dx, dy), pixels
            (:func:`ecc_jax.bspline.bspline_field` makes the field of them).
        field: (H, W, 2) the dense displacement, ``field[y, x] = (dx, dy)``: template
            (x, y) -> image (x + dx, y + dy); ``ej.warp_field(image, field)`` aligns.
        rho: the correlation of the prefiltered images (over the valid pixels) at the start
            of the finest level's last iteration, whose update then moved the field by less
            than ``tol`` RMS where CONVERGED; NaN if no iteration ran (``max_iters=0``).
        status: int32 :class:`~ecc_jax.Status` of the finest level.
        iterations: (levels,) int32 iterations run per level, coarse first.

    Examples:
        >>> from ecc_jax.synthetic import nonrigid_pair
        >>> template, image, true = nonrigid_pair(128)
        >>> res = ej.align_freeform(template, image, grid=(3, 3))
        >>> res.control.shape, res.field.shape, ej.Status.describe(res.status)
        ((6, 6, 2), (128, 128, 2), 'CONVERGED')
    """

    control: Float[Array, "ny nx 2"]
    field: Float[Array, "H W 2"]
    rho: Float[Array, ""]
    status: Int[Array, ""]
    iterations: Int[Array, " L"]

    @property
    def converged(self) -> Bool[Array, ""]:
        """True where the finest level met ``tol``.

        Examples:
            >>> from ecc_jax.synthetic import nonrigid_pair
            >>> template, image, _ = nonrigid_pair(96)
            >>> bool(ej.align_freeform(template, image, grid=(2, 2)).converged)
            True
        """
        return self.status == Status.CONVERGED


def align_freeform(
    template,
    image,
    *,
    grid: tuple[int, int] = FREEFORM_DEFAULTS["grid"],
    init=None,
    template_mask=None,
    image_mask=None,
    levels=FREEFORM_DEFAULTS["levels"],
    blur_sigma: float = FREEFORM_DEFAULTS["blur_sigma"],
    max_iters: int = FREEFORM_DEFAULTS["max_iters"],
    tol: float = FREEFORM_TOL,
    smoothness: float = FREEFORM_DEFAULTS["smoothness"],
) -> FreeformAlignment:
    """Non-rigid alignment: the cubic B-spline field that maximises the ECC criterion.

    See :mod:`ecc_jax.freeform` for the step. The field contains every affine warp, so no
    global alignment is needed for moderate motion; for large motion pass ``init`` a
    global warp (for example ``ej.align(template, image).warp``).

    Args:
        template: (H, W) or (H, W, C) reference image (its grid is the field's).
        image: (H', W') or (H', W', C) image, same channel count; may be larger.
        grid: (gy, gx) cells of the control grid over the template (each >= 1):
            ``(gy + 3) (gx + 3)`` nodes, 2 parameters each.
        init: None (the identity), a (3, 3) / (2, 3) warp (its field, exact for an
            affine warp: :func:`ecc_jax.bspline.affine_control`), or (gy + 3, gx + 3, 2)
            control displacements (a previous result's ``control``).
        template_mask: optional (H, W) mask of the template pixels to use.
        image_mask: optional (H', W') mask of the image's valid pixels.
        levels: pyramid levels (>= 1), or ``"auto"``: halve while the coarsest side stays
            at least 100 px.
        blur_sigma: the Gaussian prefilter of both images, px (0: none).
        max_iters: iterations per level (>= 0).
        tol: stop a level when the RMS change of the field over the template is below
            ``tol`` px (finest level; ``2 tol`` on the coarse ones).

    Returns:
        A :class:`FreeformAlignment`: ``control``, ``field``, ``rho``, ``status``,
        ``iterations``. Numerical trouble is a status (NO_OVERLAP, NONFINITE,
        DEGENERATE, DIVERGED: the field then is the last good one), never an exception.

    Raises:
        TypeError, ValueError: for bad arguments, naming them.

    Examples:
        >>> from ecc_jax.synthetic import nonrigid_pair
        >>> template, image, true = nonrigid_pair(128)  # a smooth field of up to 4 px
        >>> res = ej.align_freeform(template, image, grid=(3, 3))
        >>> error = np.linalg.norm(np.asarray(res.field) - true, axis=-1)[16:-16, 16:-16]
        >>> bool(np.sqrt(np.mean(error**2)) < 0.1)  # px RMS inside
        True
        >>> aligned = ej.warp_field(image, res.field)  # the image on the template grid
    """
    t = as_image(template, "template")
    i = as_image(image, "image")
    check_channels(t, i)
    static = _static_options(t.shape[:2], grid, levels, blur_sigma, max_iters, smoothness)
    arrays = dict(
        template=t,
        image=i,
        init=_check_init(init, t.shape[:2], static["cells"]),
        template_mask=check_mask(template_mask, t.shape[:2], "template_mask"),
        image_mask=check_mask(image_mask, i.shape[:2], "image_mask"),
        tol=np.asarray(check_nonnegative(tol, "tol"), np.float32),
    )
    return _align_freeform(arrays, **static)


def align_freeform_batch(
    template,
    images,
    *,
    grid: tuple[int, int] = FREEFORM_DEFAULTS["grid"],
    init=None,
    template_mask=None,
    image_mask=None,
    levels=FREEFORM_DEFAULTS["levels"],
    blur_sigma: float = FREEFORM_DEFAULTS["blur_sigma"],
    max_iters: int = FREEFORM_DEFAULTS["max_iters"],
    tol: float = FREEFORM_TOL,
    smoothness: float = FREEFORM_DEFAULTS["smoothness"],
) -> FreeformAlignment:
    """:func:`align_freeform` of a batch of images to one template (a stack to its reference).

    The template's levels (its pyramid, prefilter and Gram matrices) are computed once;
    the images follow one another (``jax.lax.map``: on the CPU a sequential loop keeps each
    image in cache and lets each stop after its own iterations, where ``jax.vmap`` batches
    the gathers and runs every pair to the slowest one, measured 2x slower).

    Args:
        template: (H, W) or (H, W, C) reference image.
        images: (B, H', W') or (B, H', W', C) images, one rank more than ``template``.
        grid, levels, blur_sigma, max_iters, tol: as :func:`align_freeform`'s, shared.
        init: None, one start (a warp or control displacements, as :func:`align_freeform`'s)
            shared by all, or (B, gy + 3, gx + 3, 2) control displacements, one per image.
        template_mask: optional (H, W) mask of the template.
        image_mask: None, one (H', W') mask, or (B, H', W') masks.

    Returns:
        A :class:`FreeformAlignment` whose fields have a leading axis B.

    Raises:
        TypeError, ValueError: for bad arguments, naming them.

    Examples:
        >>> from ecc_jax.synthetic import nonrigid_stack
        >>> frames, fields = nonrigid_stack(3, 96)  # frame 0 -> frame i through fields[i]
        >>> res = ej.align_freeform_batch(frames[0], frames, grid=(3, 3))
        >>> res.field.shape, res.status.tolist()
        ((3, 96, 96, 2), [0, 0, 0])
    """
    t = as_image(template, "template")
    stack = as_numeric(images, "images")
    if stack.ndim != jnp.ndim(template) + 1:
        raise ValueError(
            f"images must be (B, H, W) or (B, H, W, C), one rank more than template, "
            f"got shape {stack.shape}"
        )
    check_image(stack[0], "images")
    stack = cast(stack, float_dtype(stack.dtype))
    stack = stack[..., None] if stack.ndim == 3 else stack
    check_channels(t, stack[0])
    static = _static_options(t.shape[:2], grid, levels, blur_sigma, max_iters, smoothness)
    starts = init
    if init is not None and jnp.ndim(init) != 4:
        starts = _check_init(init, t.shape[:2], static["cells"])
    elif init is not None:
        starts = jnp.asarray(init)
        if starts.shape[0] != stack.shape[0]:
            raise ValueError(f"init must have one start per image, got shape {starts.shape}")
        _check_init(starts[0], t.shape[:2], static["cells"])
    masks = image_mask
    if image_mask is not None:
        masks = jnp.asarray(image_mask)
        one = masks if masks.ndim == 2 else masks[0]
        check_mask(one, stack.shape[1:3], "image_mask")
        masks = masks.astype(bool)
    arrays = dict(
        template=t,
        images=stack,
        init=starts,
        template_mask=check_mask(template_mask, t.shape[:2], "template_mask"),
        image_mask=masks,
        tol=np.asarray(check_nonnegative(tol, "tol"), np.float32),
    )
    return _align_freeform_batch(arrays, **static)


def _static_options(shape, grid, levels, blur_sigma, max_iters, smoothness) -> dict:
    """The compiled program's options, checked (ValueError / TypeError naming them)."""
    cells = check_grid(grid)
    if isinstance(levels, str) and levels == "auto":
        levels = 1 + max(int(math.log2(min(shape) / AUTO_COARSEST_SIDE)), 0)
    levels = check_int(levels, "levels", 1)
    coarsest = min(shape) / 2 ** (levels - 1)
    if coarsest < 4 * max(cells):
        raise ValueError(
            f"levels={levels} is too many for a {shape[0]}x{shape[1]} template and grid "
            f"{cells}: the coarsest level needs at least 4 pixels per cell"
        )
    return dict(
        cells=cells,
        levels=levels,
        blur_sigma=check_nonnegative(blur_sigma, "blur_sigma"),
        max_iters=check_int(max_iters, "max_iters", 0),
        smoothness=check_nonnegative(smoothness, "smoothness"),
    )


def _check_init(init, shape, cells):
    """None, or the start's control displacements (a warp's, exactly for an affine one)."""
    if init is None:
        return None
    init = jnp.asarray(init)
    nodes = (cells[0] + 3, cells[1] + 3, 2)
    if init.shape in ((3, 3), (2, 3)):
        return affine_control(init, shape, cells)
    if init.shape != nodes:
        raise ValueError(
            f"init must be None, a (3, 3) / (2, 3) warp or {nodes} control displacements "
            f"(grid {cells}), got shape {init.shape}"
        )
    return init


@eqx.filter_jit
def _align_freeform(arrays: dict, **static):
    """The whole of :func:`align_freeform`, compiled once per static configuration."""
    return freeform_core(**arrays, **static)


@eqx.filter_jit
def _align_freeform_batch(arrays: dict, *, cells, levels, blur_sigma, max_iters, smoothness):
    """The whole of :func:`align_freeform_batch`, compiled once per static configuration."""
    images, init, mask, tol = (arrays[k] for k in ("images", "init", "image_mask", "tol"))
    dtype = jnp.result_type(arrays["template"].dtype, images.dtype)
    template = arrays["template"].astype(dtype)
    sides = template_levels(
        template, arrays["template_mask"], cells, levels, blur_sigma, smoothness
    )
    per_image = {"image": images.astype(dtype)}
    if init is not None and init.ndim == 4:
        per_image["init"] = init
    if mask is not None and mask.ndim == 3:
        per_image["image_mask"] = mask
    shared = {"init": init, "image_mask": mask, "tol": tol, "blur_sigma": blur_sigma}

    def one(batched):
        options = {**shared, **batched}
        return align_to_levels(sides, max_iters=max_iters, **options)

    return jax.lax.map(one, per_image)


class Level(NamedTuple):
    """One pyramid level's template side: what every iteration and every frame shares."""

    template: Float[Array, "C H W"]  # prefiltered, channels first
    mask: Bool[Array, "H W"]
    By: Float[Array, "H ny"]
    Bx: Float[Array, "W nx"]
    hessian: SpdSolver  # of the template's Gram matrix plus the penalty
    penalty: Float[Array, "N N"]  # the bending energy's, in the Gram matrix's units
    variance: Float[Array, ""]  # the template's sum of squares about its means
    peak2: Float[Array, ""]  # its largest square (the rounding scale of its sums)


def freeform_core(
    template,
    image,
    init,
    template_mask,
    image_mask,
    tol,
    *,
    cells,
    levels,
    blur_sigma,
    max_iters,
    smoothness,
) -> FreeformAlignment:
    """:func:`align_freeform` on checked (H, W, C) images (traceable)."""
    dtype = jnp.result_type(template.dtype, image.dtype)
    sides = template_levels(
        template.astype(dtype), template_mask, cells, levels, blur_sigma, smoothness
    )
    return align_to_levels(
        sides, image.astype(dtype), image_mask, init, tol, blur_sigma, max_iters=max_iters
    )


def template_levels(
    template, template_mask, cells, levels: int, blur_sigma, smoothness: float
) -> tuple[Level, ...]:
    """Every level's template side, finest first: what all images aligned to it share."""
    H, W = template.shape[:2]
    mask = jnp.ones((H, W), bool) if template_mask is None else template_mask
    spacing = ((H - 1) / cells[0], (W - 1) / cells[1])
    return tuple(
        template_level(t, m, (spacing[0] / 2**level, spacing[1] / 2**level), cells, smoothness)
        for level, (t, m) in enumerate(_pyramid(template, mask, blur_sigma, levels))
    )


def align_to_levels(sides, image, image_mask, init, tol, blur_sigma, *, max_iters: int):
    """Coarse to fine over the template's levels: the :class:`FreeformAlignment` of one image."""
    levels = len(sides)
    finest = sides[0]
    mask = jnp.ones(image.shape[:2], bool) if image_mask is None else image_mask
    pyramid = _pyramid(image, mask, blur_sigma, levels)
    shape = (finest.By.shape[1], finest.Bx.shape[1], 2)
    control = jnp.zeros(shape, image.dtype) if init is None else init.astype(image.dtype)
    control = control / 2 ** (levels - 1)
    counts = []
    for level in reversed(range(levels)):
        i, i_mask = pyramid[level]
        source = source_of(i, None if image_mask is None else i_mask)
        level_tol = tol / 2**level * (COARSE_TOL_FACTOR if level else 1)
        found, k, status, rho = iterate(sides[level], source, control, level_tol, max_iters)
        counts.append(k)
        # A failed coarse level hands its start on; the finest level's status is the answer.
        control = jnp.where(Status.ok(status) | (level == 0), found, control)
        if level:
            control = 2 * control
    field = bspline_field(control, finest.template.shape[1:])
    return FreeformAlignment(control, field, rho, status, jnp.stack(counts))


def _pyramid(image, mask, blur_sigma, levels):
    """[(image, mask)] finest first: prefiltered by ``blur_sigma``, then halved."""
    if blur_sigma > 0:
        image = gaussian_blur(image, blur_sigma, mask=mask)
    out = [(image, mask)]
    for _ in range(levels - 1):
        out.append(pyramid_down(*out[-1]))
    return out


class Source(NamedTuple):
    """An image packed for :func:`sample_bilinear`, padded by one pixel."""

    planes: Float[Array, "C Hp Wp"]  # less its mean, zero where invalid, edge-padded
    invalid: Float[Array, "Hp Wp"] | None  # 1 = invalid pixel (padding too); None: all valid


def source_of(image: Float[Array, "H W C"], mask: Bool[Array, "H W"] | None) -> Source:
    """Pack an image and its mask (None: all valid), less its mean (ECC ignores offsets;
    the one-pass sums of a step then lose no precision to it)."""
    planes = jnp.moveaxis(image, -1, 0)
    valid = jnp.ones(planes.shape[1:], bool) if mask is None else mask
    offset = jnp.sum(planes * valid, axis=(1, 2), keepdims=True) / jnp.maximum(valid.sum(), 1)
    planes = (planes - offset) * valid
    planes = jnp.pad(planes, ((0, 0), (1, 1), (1, 1)), "edge")
    if mask is None:
        return Source(planes, None)
    return Source(planes, jnp.pad((~mask).astype(image.dtype), 1, constant_values=1))


def image_gradients(planes: Float[Array, "C H W"]):
    """(d/dx, d/dy) of channel-first planes, as :func:`ecc_jax.image_gradients`."""
    return jnp.gradient(planes, axis=2), jnp.gradient(planes, axis=1)


def sample_bilinear(source: Source, points: Float[Array, "K 2"]):
    """Bilinear samples of every plane at points (K, 2) = (x, y): (P, K), and their
    validity (K,): every tap of non-zero weight an in-bounds valid pixel (the rule of
    :func:`ecc_jax.sampling.sample_planes`, with the invalidity gathered only for a mask).
    """
    P, Hp, Wp = source.planes.shape
    first = jnp.floor(points)
    t = points - first
    tx, ty = t[:, 0], t[:, 1]
    # A tap of zero weight may sit on the last row or column (t == 0 there).
    last = jnp.asarray([Wp - 3, Hp - 3], points.dtype) + (t == 0)
    inside = jnp.all((first >= 0) & (first <= last), axis=1)
    corner = jnp.where(inside[:, None], first + 1, 0).astype(jnp.int32)  # in the padding
    # The flat index as a (K, 2) x (2,) integer product: XLA forms it once for all taps.
    base = (corner @ jnp.array([1, Wp], jnp.int32)).astype(jnp.uint32)
    weights = ((1 - tx) * (1 - ty), tx * (1 - ty), (1 - tx) * ty, tx * ty)

    def interpolate(plane):
        taps = [plane.at[base + o].get(mode="promise_in_bounds") for o in (0, 1, Wp, Wp + 1)]
        return sum(w * v for w, v in zip(weights, taps, strict=True))

    values = jnp.stack([interpolate(p) for p in source.planes.reshape(P, -1)])
    if source.invalid is None:
        return values, inside
    return values, inside & (interpolate(source.invalid.reshape(-1)) == 0)


def _basis_gram(blocks, By, Bx):
    """``sum_p By_i By_k Bx_j Bx_l A_p`` for A (H, W): an (ny, nx, ny, nx) block."""
    ny, nx = By.shape[1], Bx.shape[1]
    By2 = (By[:, :, None] * By[:, None, :]).reshape(By.shape[0], -1)
    Bx2 = (Bx[:, :, None] * Bx[:, None, :]).reshape(Bx.shape[0], -1)
    S = By2.T @ blocks @ Bx2  # (ny ny, nx nx)
    return S.reshape(ny, ny, nx, nx).transpose(0, 2, 1, 3)


def _project(By, X, Bx):
    """``By^T X_c Bx`` summed over channels: X (C, H, W) -> (ny, nx)."""
    return By.T @ jnp.sum(X, axis=0) @ Bx


def template_level(template, mask, spacing, cells, smoothness: float) -> Level:
    """The template side of one level: the template's Gram matrix over its valid pixels.

    ``G_t^T G_t`` with ``G_t`` the column-centred Jacobian of the template (its gradients
    times the basis), in the parameter order of ``control.reshape(-1)`` (ny, nx, 2).
    """
    H, W = template.shape[:2]
    dtype = template.dtype
    By = jnp.asarray(bspline_basis(H, cells[0], spacing[0]), dtype)
    Bx = jnp.asarray(bspline_basis(W, cells[1], spacing[1]), dtype)
    planes = jnp.moveaxis(template, -1, 0)
    m = mask.astype(dtype)
    grads = tuple(g * m for g in image_gradients(planes))
    ny, nx = By.shape[1], Bx.shape[1]
    gram = [[_basis_gram(jnp.sum(gc * gd, axis=0), By, Bx) for gd in grads] for gc in grads]
    hessian = jnp.stack([jnp.stack(row, axis=-1) for row in gram], axis=2)  # (ny nx 2 ny nx 2)
    hessian = hessian.reshape(2 * ny * nx, 2 * ny * nx)
    n = jnp.maximum(m.sum(), 1)
    sums = jnp.stack([_project(By, g, Bx) for g in grads], axis=-1).reshape(-1)
    hessian = hessian - jnp.outer(sums, sums) / n
    scale = jnp.mean(jnp.diagonal(hessian))
    R = jnp.asarray(bending_energy((ny, nx)), dtype)
    penalty = smoothness * scale / jnp.mean(jnp.diagonal(R)) * R
    hessian = hessian + penalty + HESSIAN_DAMPING * scale * jnp.eye(hessian.shape[0], dtype=dtype)
    # Centred once: the one-pass sums of every step are then about a zero mean.
    centred = (planes - jnp.sum(planes * m, axis=(1, 2), keepdims=True) / n) * m
    variance, peak2 = jnp.sum(centred * centred), jnp.max(centred * centred)
    return Level(centred, mask, By, Bx, SpdSolver.of(hessian), penalty, variance, peak2)


class _Sums(NamedTuple):
    a_dot_b: Float[Array, ""]
    a_norm2: Float[Array, ""]
    b_norm2: Float[Array, ""]
    G_a: Float[Array, " N"]
    G_b: Float[Array, " N"]
    n_valid: Int[Array, ""]
    finite: Bool[Array, ""]
    flat: Bool[Array, ""]


def warped_at(level: Level, source: Source, control):
    """The image warped by ``control`` onto the level's grid, (C, H, W), zero where invalid,
    and its validity (H, W) (the level's template mask included)."""
    C, H, W = level.template.shape
    y, x = jnp.meshgrid(*(jnp.arange(n, dtype=control.dtype) for n in (H, W)), indexing="ij")
    d = field_of(control, level.By, level.Bx)
    points = jnp.stack([x + d[..., 0], y + d[..., 1]], axis=-1).reshape(-1, 2)
    # The barrier keeps XLA from fusing the gathers into each of their consumers.
    values, valid = jax.lax.optimization_barrier(sample_bilinear(source, points))
    valid = valid.reshape(H, W) & level.mask
    return jnp.where(valid, values.reshape(C, H, W), 0), valid


def centred_pair(level: Level, warped, valid):
    """The template ``a`` and the warped image ``b`` (C, H, W), centred over ``valid``
    (per channel) and zero elsewhere."""
    m = valid.astype(warped.dtype)
    n = jnp.maximum(m.sum(), 1)

    def centred(v):
        return (v - jnp.sum(v * m, axis=(1, 2), keepdims=True) / n) * m

    return centred(level.template), centred(warped)


def step_sums(level: Level, source: Source, control) -> _Sums:
    """Every sum of one FA-ECC step at ``control``: the template ``a`` and the warped image
    ``b``, both centred over the valid pixels, and their projections on the Jacobian.

    The Jacobian is the warped image's own gradient (central differences on the grid, where
    both neighbours are valid) times the basis: at a smooth, near-identity field it is the
    image's gradient at the warped points, and the truth stays a fixed point whatever the
    difference (there ``lambda a - b = 0``).
    """
    warped, valid = warped_at(level, source, control)
    gx, gy = image_gradients(warped)
    pad = jnp.pad(valid, 1)
    valid = valid & pad[1:-1, :-2] & pad[1:-1, 2:] & pad[:-2, 1:-1] & pad[2:, 1:-1]
    a, b = centred_pair(level, warped, valid)
    G_a = jnp.stack([_project(level.By, g * a, level.Bx) for g in (gx, gy)], axis=-1)
    G_b = jnp.stack([_project(level.By, g * b, level.Bx) for g in (gx, gy)], axis=-1)
    a_dot_b, a_norm2, b_norm2 = jnp.sum(a * b), jnp.sum(a * a), jnp.sum(b * b)
    n = valid.sum()
    finite = jnp.isfinite(b_norm2) & jnp.isfinite(a_dot_b) & jnp.all(jnp.isfinite(G_b))
    finite = finite & jnp.all(jnp.isfinite(control))
    flat = no_variance(b_norm2, n, jnp.max(jnp.abs(b)) ** 2) | no_variance(a_norm2, n, level.peak2)
    return _Sums(a_dot_b, a_norm2, b_norm2, G_a.reshape(-1), G_b.reshape(-1), n, finite, flat)


def step(level: Level, source, control):
    """One FA-ECC step: ``(dp (ny, nx, 2), rho at control, status)``."""
    s = step_sums(level, source, control)
    a_norm = jnp.sqrt(jnp.maximum(s.a_norm2, 0))
    to_unit = 1 / jnp.where(a_norm > 0, a_norm, 1)
    # The template's Gram matrix, scaled to the warped image's: gains cancel in the step.
    ratio = s.b_norm2 / jnp.where(level.variance > 0, level.variance, 1)
    hessian = level.hessian._replace(scale=level.hessian.scale * jnp.sqrt(ratio))
    dp, defined = ecc_perturbation(s.a_dot_b * to_unit, s.b_norm2, s.G_a * to_unit, s.G_b, hessian)
    # The penalty's gradient, in the same scaled units: ratio R c through ratio H.
    dp = dp - level.hessian.solve(level.penalty @ control.reshape(-1))
    rho = correlation_of_sums(s.a_dot_b, s.a_norm2, s.b_norm2)
    degenerate = s.flat | ~level.hessian.ok | ~defined | ~(ratio > 0)
    status = step_status(dp.shape[0], s.n_valid, s.finite, degenerate, dp)
    return dp.reshape(control.shape), rho, status


def field_change(level: Level, dp) -> Float[Array, ""]:
    """The RMS over the level's grid of the field of ``dp``, exactly: ``mean |B dp|^2``."""
    Sy = level.By.T @ level.By / level.By.shape[0]
    Sx = level.Bx.T @ level.Bx / level.Bx.shape[0]
    return jnp.sqrt(jnp.einsum("ik,ijc,jl,klc->", Sy, dp, Sx, dp))


def iterate(level: Level, source, control, tol, max_iters: int):
    """A level's iterations: ``(control, iterations, status, rho)``, rho at the start of the
    last iteration (NaN if none ran).

    Stops when the field's RMS change is below ``tol`` (CONVERGED), after ``max_iters``
    (MAX_ITERS), at a failed step (its status; ``control`` is the last good one), or when
    the field moves more than a quarter of the template's side from the start (DIVERGED).
    """
    start = control
    reach = max(level.template.shape[1:]) / 4
    By, Bx = level.By[::8], level.Bx[::8]  # the field every 8 px: where divergence shows

    def running(state):
        return state[2] == RUNNING

    def body(state):
        k, control, _, _ = state
        dp, rho, status = step(level, source, control)
        moved = control + dp
        status = jnp.where(field_change(level, dp) < tol, Status.CONVERGED, status)
        diverged = jnp.max(jnp.abs(field_of(moved - start, By, Bx))) > reach
        status = jnp.where((status <= Status.CONVERGED) & diverged, Status.DIVERGED, status)
        ok = (status == RUNNING) | (status == Status.CONVERGED)
        status = jnp.where((status == RUNNING) & (k + 1 >= max_iters), Status.MAX_ITERS, status)
        return k + 1, jnp.where(ok, moved, control), status.astype(jnp.int32), rho

    zero = jnp.full((), jnp.nan, control.dtype)
    first = jnp.where(max_iters > 0, RUNNING, Status.MAX_ITERS).astype(jnp.int32)
    k, control, status, rho = jax.lax.while_loop(
        running, body, (jnp.zeros((), jnp.int32), control, first, zero)
    )
    return control, k, status, rho
