"""Non-rigid alignment by a B-spline free-form deformation under ECC: :func:`align_freeform`.

The motion is :mod:`ecc_jax.bspline`'s dense point map, template ``p -> p + d(p)`` with
``d`` a cubic B-spline of ``(gy + 3, gx + 3)`` control displacements. It is linear in
them, so each iteration is FA-ECC's closed-form step (Theorem I, eqs. 16-18), with the
Jacobian ``dI_w(p) / dc[i, j] = By_i(y) Bx_j(x) grad I(p + d(p))``: sparse (each pixel
moves with 4x4 nodes) and separable, so every sum of a step is a pair of small matrix
products ``By^T X Bx`` instead of a pass over an (H W) x (2 ny nx) matrix.

* ``G^T a`` and ``G^T b`` use the warped image's own gradients (central differences on the
  grid: at a smooth, near-identity field, the image's gradients at the warped points), so a
  fixed point is a stationary point of the correlation itself: at ``dp = 0`` Theorem I's
  ``lambda`` is ``||b||^2 / a^T b`` whatever the Hessian, and ``G^T (lambda a - b) = 0`` is
  ``d rho / dc = 0``.
* The Hessian ``G^T G`` is the template's (its gradients in place of the warped image's,
  scaled by the two images' variance ratio), computed once per template and level. It sets
  only the rate of convergence, and a stack's frames share it.
* A bending-energy penalty (``smoothness`` times the Gram matrix's mean diagonal, per unit
  of :func:`ecc_jax.bspline.bending_energy`'s) joins the Hessian and the step, so the answer
  is the stationary point of the correlation less that penalty: it settles the control
  points that few pixels see and costs affine fields nothing. ``1e-4`` of the mean diagonal
  on the diagonal keeps the factorisation defined where no pixel sees a node.

Coarse to fine: ``levels`` pyramid levels, the same nodes at every level (spacing and
displacements halved per level); the images are prefiltered by a Gaussian of
``blur_sigma`` px first (measured: pixel-scale texture needs it, smooth scenes lose
nothing, ``RESULTS.md``, issue 29). A level stops when the RMS over the template of the
field's change falls below ``tol`` (px of the finest level). One level's machinery (the
template's side, the sampling, the step and the iterations) is :mod:`ecc_jax.freeform.level`.

Derivatives (``jax.grad``, ``jax.jacfwd``) are those of the finest level's fixed point, by the
implicit function theorem (:mod:`ecc_jax.adjoint`), not of the iterations.
"""

from __future__ import annotations

import math
from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ..adjoint import failed_pair_residual, implicit_solve, stand_in
from ..bspline import affine_control, bspline_field
from ..checks import SEARCH, check_grid, check_int, check_mask, check_nonnegative
from ..objective import check_channels
from ..results import Status
from ..sampling import (
    as_image,
    as_numeric,
    cast,
    check_image,
    float_dtype,
    gaussian_blur,
    pyramid_down,
)
from ..search import MIN_OVERLAP, best_translation
from .level import Level, iterate, source_of, step, template_level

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
    global alignment is needed for moderate motion; for large motion pass ``init="search"``
    (a translation) or a global warp (for example ``ej.align(template, image).warp``).

    Args:
        template: (H, W) or (H, W, C) reference image (its grid is the field's).
        image: (H', W') or (H', W', C) image, same channel count; may be larger.
        grid: (gy, gx) cells of the control grid over the template (each >= 1):
            ``(gy + 3) (gx + 3)`` nodes, 2 parameters each.
        init: None (the identity), ``"search"`` (the integer translation of
            :func:`ecc_jax.search_translation` between the coarsest pyramid level's images:
            for motions beyond the pyramid's reach, several px), a (3, 3) / (2, 3) warp
            (its field, exact for an affine warp: :func:`ecc_jax.bspline.affine_control`),
            or (gy + 3, gx + 3, 2) control displacements (a previous result's ``control``).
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
    options = dict(grid=grid, levels=levels, blur_sigma=blur_sigma, max_iters=max_iters)
    static, tol = _options(t.shape[:2], **options, tol=tol, smoothness=smoothness)
    arrays = dict(
        template=t,
        image=i,
        init=_check_init(init, t.shape[:2], static["cells"]),
        template_mask=check_mask(template_mask, t.shape[:2], "template_mask"),
        image_mask=check_mask(image_mask, i.shape[:2], "image_mask"),
        tol=tol,
    )
    return _align_freeform(arrays, **static)


def align_freeform_batch(
    template, images, *, init=None, template_mask=None, image_mask=None, **options
) -> FreeformAlignment:
    """:func:`align_freeform` of a batch of images to one template (a stack to its reference).

    The template's levels (its pyramid, prefilter and Gram matrices) are computed once;
    the images follow one another (``jax.lax.map``: on the CPU a sequential loop keeps each
    image in cache and lets each stop after its own iterations, where ``jax.vmap`` batches
    the gathers and runs every pair to the slowest one, measured 2x slower).

    Args:
        template: (H, W) or (H, W, C) reference image.
        images: (B, H', W') or (B, H', W', C) images, one rank more than ``template``.
        init: None, ``"search"`` (each image's own, as :func:`align_freeform`'s), one start
            (a warp or control displacements) shared by all, or (B, gy + 3, gx + 3, 2)
            control displacements, one per image.
        template_mask: optional (H, W) mask of the template.
        image_mask: None, one (H', W') mask, or (B, H', W') masks.
        **options: :func:`align_freeform`'s other options (``grid``, ``levels``,
            ``blur_sigma``, ``max_iters``, ``tol``, ``smoothness``), shared.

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
    static, tol = _options(t.shape[:2], **options)
    starts = init
    if isinstance(init, str) or (init is not None and jnp.ndim(init) != 4):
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
        tol=tol,
    )
    return _align_freeform_batch(arrays, **static)


def _options(
    shape,
    grid=FREEFORM_DEFAULTS["grid"],
    levels=FREEFORM_DEFAULTS["levels"],
    blur_sigma=FREEFORM_DEFAULTS["blur_sigma"],
    max_iters=FREEFORM_DEFAULTS["max_iters"],
    tol=FREEFORM_TOL,
    smoothness=FREEFORM_DEFAULTS["smoothness"],
):
    """The options, checked (ValueError / TypeError naming them): the compiled program's
    static ones (a dict) and ``tol`` (a numpy scalar, traced)."""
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
    static = dict(
        cells=cells,
        levels=levels,
        blur_sigma=check_nonnegative(blur_sigma, "blur_sigma"),
        max_iters=check_int(max_iters, "max_iters", 0),
        smoothness=check_nonnegative(smoothness, "smoothness"),
    )
    return static, np.asarray(check_nonnegative(tol, "tol"), np.float32)


def _check_init(init, shape, cells):
    """None, ``"search"``, or the start's control displacements (a warp's, exactly for an
    affine one)."""
    if init is None or (isinstance(init, str) and init == SEARCH):
        return init
    if isinstance(init, str):
        raise ValueError(
            f"init must be None, 'search', a warp or control displacements, got {init!r}"
        )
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
    if init is not None and not isinstance(init, str) and init.ndim == 4:
        per_image["init"] = init
    if mask is not None and mask.ndim == 3:
        per_image["image_mask"] = mask
    shared = {"init": init, "image_mask": mask, "tol": tol, "blur_sigma": blur_sigma}

    def one(batched):
        options = {**shared, **batched}
        return align_to_levels(sides, max_iters=max_iters, **options)

    return jax.lax.map(one, per_image)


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
    """Coarse to fine over the template's levels: the :class:`FreeformAlignment` of one image.

    Its ``control`` and ``rho`` (and so its ``field``) carry the implicit-function-theorem
    derivative of the finest level's solution (:mod:`ecc_jax.adjoint`): the iterations are
    not differentiated, the fixed point of the finest level's step is.
    """
    inputs = (sides, image, image_mask, init, tol)
    result = implicit_solve(
        inputs,
        solve=partial(_solve_levels, blur_sigma=blur_sigma, max_iters=max_iters),
        residual=partial(_residual, blur_sigma=blur_sigma),
        root_of=_control_and_rho,
    )
    field = bspline_field(result.control, sides[0].template.shape[1:])
    return eqx.tree_at(lambda r: r.field, result, field)


def _control_and_rho(result: FreeformAlignment):
    return result.control, result.rho


def _residual(root, result: FreeformAlignment, inputs, *, blur_sigma):
    """The implicit adjoint's ``F`` (:func:`ecc_jax.adjoint.implicit_solve`): the finest
    level's FA-ECC step and rho's definition at ``root`` (a failed pair's: ``root -
    returned``, on a stand-in image so that no NaN flows back)."""
    control, rho = root
    sides, image, image_mask, _, _ = inputs
    ok = Status.ok(result.status)
    image = stand_in(ok, image)
    image_mask = None if image_mask is None else jnp.where(ok, image_mask, True)
    finest, finest_mask = _pyramid(image, image_mask, blur_sigma, 1)[0]
    dp, rho_at, _ = step(sides[0], source_of(finest, finest_mask), jnp.where(ok, control, 0))
    returned = (result.control, result.rho)
    return failed_pair_residual(ok, dp, rho - rho_at, root, returned)


def _solve_levels(inputs, *, blur_sigma, max_iters: int) -> FreeformAlignment:
    """The iterations of :func:`align_to_levels`, coarse to fine (not differentiated)."""
    sides, image, image_mask, init, tol = inputs
    levels = len(sides)
    finest = sides[0]
    pyramid = _pyramid(image, image_mask, blur_sigma, levels)
    shape = (finest.By.shape[1], finest.Bx.shape[1], 2)
    if isinstance(init, str):  # SEARCH, on the coarsest level
        control = _searched_start(sides[-1], *pyramid[-1], shape)
    else:
        control = jnp.zeros(shape, image.dtype) if init is None else init.astype(image.dtype)
        control = control / 2 ** (levels - 1)
    counts = []
    for level in reversed(range(levels)):
        i, i_mask = pyramid[level]
        source = source_of(i, i_mask)
        level_tol = tol / 2**level * (COARSE_TOL_FACTOR if level else 1)
        found, k, status, rho = iterate(sides[level], source, control, level_tol, max_iters)
        counts.append(k)
        # A failed coarse level hands its start on; the finest level's status is the answer.
        control = jnp.where(Status.ok(status) | (level == 0), found, control)
        if level:
            control = 2 * control
    field = bspline_field(control, finest.template.shape[1:])
    return FreeformAlignment(control, field, rho, status, jnp.stack(counts))


def _searched_start(coarsest: Level, image, image_mask, shape):
    """The control displacements (coarsest level's units) of the integer translation that
    :func:`ecc_jax.search_translation` finds between the coarsest level's images."""
    template = jnp.moveaxis(coarsest.template, 0, -1).astype(image.dtype)
    mask = jnp.ones(image.shape[:2], bool) if image_mask is None else image_mask
    overlap = jnp.asarray(MIN_OVERLAP, image.dtype)
    translation, _ = best_translation(template, image, coarsest.mask, mask, overlap)
    return jnp.broadcast_to(translation, shape)


def _pyramid(image, mask, blur_sigma, levels):
    """[(image, mask)] finest first: prefiltered by ``blur_sigma``, then halved; a mask of
    None (every pixel valid) stays None, and the blurs need no normalisation."""
    if blur_sigma > 0:
        image = gaussian_blur(image, blur_sigma, mask=mask)
    out = [(image, mask)]
    for _ in range(levels - 1):
        coarse, coarse_mask = pyramid_down(*out[-1])
        out.append((coarse, None if mask is None else coarse_mask))
    return out
