"""The public entry point :func:`align`, its defaults, and the compiled core.

Data flows one way. :func:`align` validates and converts its inputs in Python
(:mod:`ecc_jax.checks`: errors are raised here, at trace time, naming the argument),
then calls one jit-compiled core per static configuration. The core builds the
pyramid and runs the generic coarse-to-fine driver (:mod:`ecc_jax.coarse_to_fine`)
with the per-level loop (:mod:`ecc_jax.loop`) on a :class:`~ecc_jax.objective.Problem`
per level; with ``adjoint="implicit"`` the whole is wrapped in the implicit adjoint
(:mod:`ecc_jax.adjoint`).
"""

from __future__ import annotations

from functools import cache, partial
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Shaped

from . import search
from .adjoint import failed_pair_residual, implicit_solve, stand_in_unless
from .checks import (
    AUTO,
    check_blur_sigma,
    check_choice,
    check_init,
    check_levels,
    check_mask,
    check_max_iters,
    check_nonnegative,
    check_relaxation,
)
from .chunking import chunked_vmap, vmap_chunk
from .coarse_to_fine import COARSE_TOL_FACTOR, LevelImages, coarse_to_fine, pyramid
from .loop import Budget, iterate, rho_at
from .methods import METHODS, AbstractMethod, Config, get_method
from .objective import Problem, build_problem, check_channels
from .prefilter import agreement, may_sharpen, refines, staged
from .results import Alignment, Status, select
from .sampling import (
    INTERPOLATIONS,
    as_mask,
    cast,
    check_image,
    check_interpolation,
    float_dtype,
    host_input,
)
from .uncertainty import corner_covariance, warp_covariance
from .uncertainty import problem as uncertainty_problem
from .warps import MOTIONS, get_motion

__all__ = ["CHOICES", "DEFAULTS", "align"]

ADJOINTS = ("implicit", "unrolled")
# align's defaults, in one place: its signature, align_stack and the CLI read them here.
DEFAULTS = {
    "motion": "affine",
    "method": "fa-ecc",
    "max_iters": 50,
    "tol": 3e-4,
    "rho_tol": None,
    "levels": AUTO,
    "blur_sigma": AUTO,
    "interpolation": "linear",
    "history": False,
    "adjoint": "implicit",
    "uncertainty": False,
    "relaxation": AUTO,
}
# The named choices of align's string options.
CHOICES = {
    "motion": tuple(MOTIONS),
    "method": tuple(METHODS),
    "interpolation": tuple(INTERPOLATIONS),
    "adjoint": ADJOINTS,
}


# ----------------------------------------------------------------------------- public API
def align(
    template,
    image,
    *,
    motion: str = DEFAULTS["motion"],
    method: str | AbstractMethod = DEFAULTS["method"],
    init=None,
    template_mask=None,
    image_mask=None,
    max_iters: int | tuple[int, ...] = DEFAULTS["max_iters"],
    tol: float = DEFAULTS["tol"],
    rho_tol: float | None = DEFAULTS["rho_tol"],
    levels: int | str = DEFAULTS["levels"],
    blur_sigma: float | str = DEFAULTS["blur_sigma"],
    interpolation: str = DEFAULTS["interpolation"],
    history: bool = DEFAULTS["history"],
    solver=None,
    adjoint: str = DEFAULTS["adjoint"],
    uncertainty: bool = DEFAULTS["uncertainty"],
    relaxation: bool | str = DEFAULTS["relaxation"],
) -> Alignment:
    """Align ``image`` to ``template`` by maximising the enhanced correlation coefficient.

    Finds the warp ``W`` (template -> image coordinates, OpenCV's ``warpMatrix``
    convention) that maximises rho between the template and the image sampled at
    ``W @ x`` over the template grid (Evangelidis & Psarakis 2008,
    doi:10.1109/TPAMI.2008.113). Works under ``jax.jit`` and ``jax.vmap``; numerical
    failure is reported in ``status``, never raised.

    Images may be bool, integer (converted to float32) or float (kept: float64 needs
    ``jax_enable_x64``); the computation runs in their common float dtype. Intensities
    are not rescaled: rho is invariant to gain and bias. Images cross to the device in
    their own dtype and are cast in the compiled call; a numpy image is first copied
    once into a buffer JAX takes as it is (:mod:`ecc_jax.sampling.host`), so writing to
    it after the call never changes the result, even before the result is ready.

    Args:
        template: (Ht, Wt) or (Ht, Wt, C) reference image I_r (its grid is the target area).
        image: (H, W) or (H, W, C) image I_w, same channel count; may be larger.
        motion: ``"translation"``, ``"euclidean"``, ``"similarity"``, ``"affine"`` or
            ``"homography"``.
        method: ``"fa-ecc"`` (forward additive ECC, Table I), ``"ic-ecc"`` (inverse
            compositional ECC, Sec. III-C), the paper's rivals ``"fa-lk"`` (forward
            additive Lucas-Kanade with gain and bias, eq. 26) and ``"sic"``
            (simultaneous inverse compositional, Baker et al.), ``"optimistix"``
            (the criterion of eq. 3 minimised by ``solver``), or an instance of a
            :class:`~ecc_jax.AbstractMethod` subclass (research code's own method).
        init: initial warp, (3, 3) or (2, 3); None for the identity; or ``"search"``:
            the identity plus the integer translation with the best masked normalised
            cross-correlation over all translations (FFT, on the coarsest level; see
            :func:`ecc_jax.search_translation`). A matrix outside the motion model is
            replaced by its nearest member. A non-finite init gives status NONFINITE
            and the identity warp.
        template_mask: optional (Ht, Wt) mask of the target area (non-zero = used).
        image_mask: optional (H, W) mask of the image's valid pixels.
        max_iters: iteration budget (>= 0), or one per pyramid level, coarse first.
        tol: stop when the parameter update's norm is below ``tol`` (the paper's T), or
            when the iterate cycles within ``tol`` (``CONVERGED``: see
            :class:`ecc_jax.Status`); ``tol=0`` runs exactly ``max_iters`` iterations.
        rho_tol: optional OpenCV-style stop when ``|rho_j - rho_{j-1}| < rho_tol``.
        levels: number of pyramid levels (1 = single scale), or ``"auto"``: as many as
            keep the coarsest template at least ``AUTO_COARSEST_SIDE`` (24) pixels a
            side (1 for a template under 48 px, 3 for 100 px, 4 for 200 px). Each
            coarser level is blurred (sigma = 1 px) and subsampled by 2
            (:func:`ecc_jax.pyramid_down`), the warp carried by
            :func:`ecc_jax.scale_warp`. A coarse level that fails or lowers rho hands
            its start warp on to the next.
        blur_sigma: Gaussian prefilter of both images on every level, in pixels of
            that level (0 = none), or ``"auto"``: ``COARSE_BLUR_SIGMA`` (1 px) on the
            coarse levels (a wider basin), and chosen from the data on the finest
            (:mod:`ecc_jax.prefilter`): it is aligned prefiltered by ``FINE_BLUR_SIGMA``
            (1 px), which removes the bias and the instability that interpolating
            pixel-scale detail brings, then without a prefilter where the unfiltered
            images agree with that answer to within their noise (where the template
            is a resampled copy of the image, as in the paper's protocol). A template
            whose own detail lies at the pixel scale skips that test (a stack's
            shared reference: for all its frames at once). The result's ``blur_sigma``
            says which.
        interpolation: ``"linear"`` or ``"cubic"`` (Keys, a = -0.5).
        history: also return ``warps`` and ``rhos`` after every iteration (of the
            finest level's stage the warp comes from).
        solver: with ``method="optimistix"``, an optimistix least-squares solver
            instance (default ``optimistix.LevenbergMarquardt`` whose own
            criterion is off, so ``tol``/``rho_tol`` decide; a solver's ``rtol``/``atol``
            test also stops the loop). Must be None for the other methods.
        adjoint: how ``warp``, ``params`` and ``rho`` are differentiated (forward and
            reverse mode): ``"implicit"`` by the implicit function theorem at the finest
            level's fixed point (memory independent of the iteration count; a failed
            pair gets a zero gradient), or ``"unrolled"`` through a fixed-length
            ``lax.scan`` over ``max_iters`` iterations with finished pairs frozen.
        uncertainty: also return error bars, ``covariance`` (N, N) of ``params`` and
            ``corner_std`` (4,) px, estimated from the noise the fit's residual shows
            (:mod:`ecc_jax.uncertainty`; one more pass over the template's pixels at
            the solution).
        relaxation: scale a forward-additive step (FA-ECC, FA-LK) by ``1 / k`` where the
            last steps show the iteration converging linearly with a steady gain ``k``
            (each step over- or undershooting by the same factor, as on pixel-scale
            texture): ``True``, ``False``, or ``"auto"``, on except for ``levels=1,
            blur_sigma=0`` (the paper's algorithm exactly). It changes the path, not the
            fixed point (the docs' Methods page, "Relaxed steps", has the rule).

    Returns:
        An :class:`~ecc_jax.Alignment` with ``warp``, ``params``, ``rho``,
        ``iterations``, ``status`` (and ``converged``), per-level statistics
        ``level_iterations``, ``level_status``, ``level_rho``, with ``history=True``
        ``warps`` and ``rhos``, with ``uncertainty=True`` ``covariance`` and
        ``corner_std``, and ``blur_sigma``, the finest level's prefilter of the answer.

    Raises:
        TypeError: for a wrong type (e.g. a non-numeric image), at call (trace) time,
            naming the argument.
        ValueError: for wrong shapes, ranks, channel counts or unknown options, at call
            (trace) time, naming the argument.

    Examples:
        >>> from ecc_jax.synthetic import demo_pair
        >>> template, image, true = demo_pair()  # true: template -> image coordinates
        >>> res = ej.align(template, image)  # affine FA-ECC, 4 pyramid levels ("auto")
        >>> print(ej.Status.describe(res.status), bool(res.rho > 0.99))
        CONVERGED True
        >>> print(ej.corner_error(np.asarray(res.warp), true, template.shape) < 0.05)  # px
        True
        >>> aligned = ej.warp_image(image, res.warp, template.shape)  # image on the template grid
    """
    # The images cross to the device in their own dtype (host.py: no host cast, the
    # caller's array never aliased) and are cast in the compiled core.
    t = host_input(check_image(template, "template"))
    i = host_input(check_image(image, "image"))
    check_channels(t, i)
    dtype = np.result_type(float_dtype(t.dtype), float_dtype(i.dtype))
    # A method may hold arrays: they are traced, the rest of it is part of the static config.
    method = get_method(method, solver)
    method_arrays, method_static = eqx.partition(method, eqx.is_array)
    n_levels = check_levels(levels, t.shape[:2])
    check_interpolation(interpolation)
    init = check_init(init, dtype)
    blurs = check_blur_sigma(blur_sigma, n_levels)
    adjoint = check_choice(adjoint, "adjoint", ADJOINTS)
    config = Config(
        motion=get_motion(motion),
        method=method_static,
        max_iters=check_max_iters(max_iters, n_levels),
        blur_sigma=blurs,
        interpolation=interpolation,
        history=bool(history),
        adjoint=adjoint,
        search=isinstance(init, str),
        uncertainty=bool(uncertainty),
        relaxation=check_relaxation(relaxation, blurs),
        vmap_chunk=vmap_chunk(method, interpolation, adjoint),
    )
    W0 = np.eye(3, dtype=dtype) if init is None or isinstance(init, str) else init
    tol = check_nonnegative(tol, "tol", concrete=False)
    rho_tol = -1.0 if rho_tol is None else check_nonnegative(rho_tol, "rho_tol", concrete=False)
    inputs = Inputs(
        t,
        i,
        check_mask(template_mask, t.shape[:2], "template_mask"),
        check_mask(image_mask, i.shape[:2], "image_mask"),
        W0,
        cast(tol, dtype),
        cast(rho_tol, dtype),
        method_arrays,
    )
    return _align_core(inputs, config=config)


# ----------------------------------------------------------------------------- the core
class Inputs(NamedTuple):
    """The traced inputs of one alignment (what derivatives are taken with respect to).

    ``template`` and ``image`` come in as given (a uint8 image stays uint8) and are cast
    to the compute dtype, that of ``W0``, in the compiled core (:func:`_in_compute_dtype`).
    """

    template: Shaped[Array, "Ht Wt C"]
    image: Shaped[Array, "H W C"]
    template_mask: Array | None
    image_mask: Array | None
    W0: Float[Array, "3 3"]
    tol: Float[Array, ""]
    rho_tol: Float[Array, ""]
    method_arrays: Any  # the array leaves of the method (e.g. of an optimistix solver)

    @property
    def finest(self) -> LevelImages:
        return LevelImages(self.template, self.image, self.template_mask, self.image_mask)


@partial(jax.jit, static_argnames="config")
def _align_core(inputs: Inputs, *, config: Config) -> Alignment:
    """The whole alignment; with ``adjoint="implicit"`` its warp, params and rho carry the
    implicit-function-theorem derivative of the finest level's solution. Under ``vmap``
    the solve runs ``config.vmap_chunk`` pairs at a time (:mod:`ecc_jax.chunking`), each
    chunk casting its own images."""
    # Full-precision products everywhere: an accelerator's default (TF32 on recent NVIDIA
    # GPUs, 10 mantissa bits) would lose the centred sums to cancellation.
    with jax.default_matmul_precision("highest"):

        def solve(x: Inputs) -> Alignment:
            return _align_levels(_in_compute_dtype(x), config)

        if config.adjoint == "unrolled":
            result = solve(inputs)
        else:

            def residual(root, result, x):
                return _residual(root, result, _in_compute_dtype(x), config=config)

            solve = chunked_vmap(solve, config.vmap_chunk)
            result = implicit_solve(inputs, solve=solve, residual=residual)
            warp = config.motion.matrix(result.params)  # (its derivative follows the params')
            result = eqx.tree_at(lambda r: r.warp, result, warp)
        return _with_uncertainty(result, inputs, config)


def _in_compute_dtype(inputs: Inputs) -> Inputs:
    """The images cast to the compute dtype, that of ``W0``."""
    dtype = inputs.W0.dtype
    return inputs._replace(template=inputs.template.astype(dtype), image=inputs.image.astype(dtype))


def _method(inputs: Inputs, config: Config) -> AbstractMethod:
    return eqx.combine(inputs.method_arrays, config.method)


def _align_levels(inputs: Inputs, config: Config) -> Alignment:
    """Coarse to fine: search (optionally), then iterate the method on every level."""
    motion, method = config.motion, _method(inputs, config)
    finite_init = jnp.all(jnp.isfinite(inputs.W0))
    levels_images = pyramid(inputs.finest, config.levels)
    W0 = inputs.W0
    if config.search:
        W0 = _searched_translation(levels_images[-1], 2.0 ** (config.levels - 1))
    params0 = motion.params(jnp.where(finite_init, W0, jnp.eye(3, dtype=W0.dtype)))

    def solve(images: LevelImages, level: int, start):
        coarse_first = config.levels - 1 - level
        budget = Budget(
            config.max_iters[coarse_first],
            inputs.tol * (1 if level == 0 else COARSE_TOL_FACTOR),
            inputs.rho_tol,
        )
        history = config.history and level == 0
        blurs = config.blur_sigma[coarse_first]

        @cache  # built where first used: a later stage's inside its branch (prefilter.staged)
        def problem(blur: float, image_gradients: bool = False) -> Problem:
            built = _problem(images, method, config, level, blur, image_gradients)
            return built.counting(finite_init)

        def run(blur: float, start, runs, tested: bool):
            counted = finite_init & runs
            return iterate(
                problem(blur).counting(runs),
                method,
                config,
                start,
                counted,
                budget,
                history,
                tested,
            )

        def refine(previous: float, blur: float, params, sums):
            # the tests' Gram passes need the image's gradients
            gradients = not method.image_gradients
            sharp, blurred = problem(blur, gradients), problem(previous, gradients)
            return refines(agreement(sharp, blurred, config, params, sums))

        sharper = len(blurs) > 1 and may_sharpen(images.template, images.template_mask, blurs)
        return staged(blurs, run, refine, start, sharper)

    return _with_level_statistics(coarse_to_fine(levels_images, solve, motion, params0))


def _residual(root, result: Alignment, inputs: Inputs, *, config: Config):
    """The implicit adjoint's ``F``: the method's fixed-point displacement and rho's
    definition on the finest level (a failed pair's: ``root - returned``)."""
    ok = Status.ok(result.status)
    identity = config.motion.identity_params(root[0].dtype)
    images, p = stand_in_unless(ok, inputs.finest, root[0], identity)
    method = _method(inputs, config)

    def residual_of(blur: float):
        problem = _problem(images, method, config, 0, blur)
        displacement = method.fixed_point(problem, config, p) - p
        return displacement, root[1] - rho_at(problem, config, p)[0]

    displacement, rho_gap = _of_returned_stage(residual_of, result, config)
    return failed_pair_residual(ok, displacement, rho_gap, root, (result.params, result.rho))


def _of_returned_stage(fn, result: Alignment, config: Config):
    """``fn(blur)`` of the finest level's stage whose answer ``result`` returns (each
    stage's value is computed; the returned one is selected)."""
    blurs = config.blur_sigma[-1]
    value = fn(blurs[0])
    for blur in blurs[1:]:
        value = select(result.blur_sigma == blur, fn(blur), value)
    return value


def _problem(
    images: LevelImages,
    method: AbstractMethod,
    config: Config,
    level: int,
    blur_sigma: float,
    image_gradients: bool = False,
) -> Problem:
    """The :class:`Problem` of one stage of a pyramid level (level 0 is the finest), with
    the gradients ``method`` needs (and the image's with ``image_gradients``)."""
    return build_problem(
        *images,
        blur_sigma=blur_sigma,
        trim_blurred_border=level == 0,
        interpolation=config.interpolation,
        image_gradients_needed=method.image_gradients or image_gradients,
        template_gradients_needed=method.template_gradients,
    )


def _with_uncertainty(result: Alignment, inputs: Inputs, config: Config) -> Alignment:
    """``result`` with its ``covariance`` and ``corner_std`` (:mod:`ecc_jax.uncertainty`),
    from the finest level at the returned warp; NaN where the status is a failure or the
    estimate is not defined. Not differentiated (``stop_gradient``)."""
    if not config.uncertainty:
        return result
    inputs, params = jax.lax.stop_gradient((_in_compute_dtype(inputs), result.params))
    motion = config.motion
    shape = inputs.template.shape[:2]

    def covariance_of(blur: float):
        problem = uncertainty_problem(
            *inputs.finest, blur_sigma=blur, interpolation=config.interpolation
        )
        return warp_covariance(problem, motion, params, config.interpolation, shape, blur)

    covariance, defined = _of_returned_stage(covariance_of, result, config)
    ok = defined & Status.ok(result.status)
    covariance = jnp.where(ok, covariance, jnp.nan)
    corner_cov = corner_covariance(motion, params, covariance, shape)
    corner_std = jnp.sqrt(jnp.trace(corner_cov, axis1=-2, axis2=-1))
    return eqx.tree_at(
        lambda r: (r.covariance, r.corner_std),
        result,
        (covariance, corner_std),
        is_leaf=lambda x: x is None,
    )


def _searched_translation(coarsest: LevelImages, scale: float) -> Float[Array, "3 3"]:
    """The translation warp found by the global masked-NCC search on the coarsest level.

    The search runs on the coarsest level (``scale`` times the finest pixel) because it
    is cheapest there; the pyramid's levels refine it.
    """
    t, i, tm, im = coarsest
    tm = as_mask(tm, t.shape[:2], "template_mask")
    im = as_mask(im, i.shape[:2], "image_mask")
    shift, _ = search.best_translation(t, i, tm, im, search.MIN_OVERLAP)
    W = jnp.eye(3, dtype=t.dtype)
    return W.at[:2, 2].set(scale * shift)


def _with_level_statistics(results: list[Alignment]) -> Alignment:
    """The finest level's result, with every level's iterations, status and rho (coarse first)."""
    finest = results[-1]
    return eqx.tree_at(
        lambda r: (r.level_iterations, r.level_status, r.level_rho),
        finest,
        tuple(jnp.stack([getattr(r, f) for r in results]) for f in ("iterations", "status", "rho")),
        is_leaf=lambda x: x is None,
    )
