"""The alignment driver: validation, pyramid, the iteration loop, termination and status.

Data flows one way. :func:`align` validates and converts its inputs in Python (errors
are raised here, at trace time, naming the argument), then calls one jit-compiled
core per static configuration. The core builds a :class:`~ecc_jax.objective.Problem`
per pyramid level and iterates the method's pure step in one loop. The loop knows
nothing about the method; the step knows nothing about termination.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
from functools import partial
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float, Int

from . import ecc, least_squares, lk, search
from .gram import correlation_at, kernel_available
from .method import Config, Method
from .objective import Problem, build_problem, check_channels
from .results import RUNNING, Alignment, Status
from .sampling import (
    INTERPOLATIONS,
    as_image,
    as_mask,
    as_warp,
    cast,
    check_interpolation,
    pyramid_down,
)
from .warps import MOTIONS, get_motion, scale_warp

__all__ = ["CHOICES", "DEFAULTS", "METHODS", "align", "align_batch"]

METHODS: dict[str, Method] = {**ecc.METHODS, **lk.METHODS, **least_squares.METHODS}
ADJOINTS = ("implicit", "unrolled")
AUTO = "auto"
# align's defaults, in one place: its signature, align_stack and the CLI read them here.
DEFAULTS = {
    "motion": "affine",
    "method": "fa-ecc",
    "max_iters": 50,
    "tol": 1e-4,
    "rho_tol": None,
    "levels": AUTO,
    "blur_sigma": AUTO,
    "interpolation": "linear",
    "history": False,
    "adjoint": "implicit",
}
# The named choices of align's string options.
CHOICES = {
    "motion": tuple(MOTIONS),
    "method": tuple(METHODS),
    "interpolation": tuple(INTERPOLATIONS),
    "adjoint": ADJOINTS,
}
# levels="auto": halve while the coarsest level keeps at least this many pixels a side.
AUTO_COARSEST_SIDE = 24
# blur_sigma="auto": the Gaussian prefilter (px of each level) of the coarse levels; the
# finest level is not prefiltered, so it keeps the unblurred images' accuracy.
COARSE_BLUR_SIGMA = 1.0
# A coarse level stops at this multiple of ``tol``: it only has to land its warp in the
# next level's basin (see benchmarks/RESULTS.md for the measurement).
COARSE_TOL_FACTOR = 100
_TAGS: frozenset = frozenset()


class LoopState(NamedTuple):
    params: Float[Array, " N"]
    carry: Any  # the method's own state (None for most methods)
    iterations: Int[Array, ""]
    status: Int[Array, ""]
    rho: Float[Array, ""]  # rho at the parameters before the last update (for rho_tol)
    start_rho: Float[Array, ""]  # rho at the level's start, from the first step (NaN before)
    warps: Float[Array, "J 3 3"] | None
    rhos: Float[Array, " J"] | None


# ----------------------------------------------------------------------------- public API
def align(
    template,
    image,
    *,
    motion: str = DEFAULTS["motion"],
    method: str = DEFAULTS["method"],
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
) -> Alignment:
    """Align ``image`` to ``template`` by maximising the enhanced correlation coefficient.

    Finds the warp ``W`` (template -> image coordinates, OpenCV's ``warpMatrix``
    convention) that maximises rho between the template and the image sampled at
    ``W @ x`` over the template grid (Evangelidis & Psarakis 2008,
    doi:10.1109/TPAMI.2008.113). Works under ``jax.jit`` and ``jax.vmap``; numerical
    failure is reported in ``status``, never raised.

    Args:
        template: (Ht, Wt) or (Ht, Wt, C) reference image I_r (its grid is the target area).
        image: (H, W) or (H, W, C) image I_w, same channel count; may be larger.
        motion: ``"translation"``, ``"euclidean"``, ``"similarity"``, ``"affine"`` or
            ``"homography"``.
        method: ``"fa-ecc"`` (forward additive ECC, Table I), ``"ic-ecc"`` (inverse
            compositional ECC, Sec. III-C), the paper's rivals ``"fa-lk"`` (forward
            additive Lucas-Kanade with gain and bias, eq. 26) and ``"sic"``
            (simultaneous inverse compositional, Baker et al.), or ``"optimistix"``
            (the criterion of eq. 3 minimised by ``solver``).
        init: initial warp, (3, 3) or (2, 3); None for the identity; or ``"search"``:
            the identity plus the integer translation with the best masked normalised
            cross-correlation over all translations (FFT, on the coarsest level; see
            :func:`ecc_jax.search_translation`). A matrix outside the motion model is
            replaced by its nearest member. A non-finite init gives status NONFINITE
            and the identity warp.
        template_mask: optional (Ht, Wt) mask of the target area (non-zero = used).
        image_mask: optional (H, W) mask of the image's valid pixels.
        max_iters: iteration budget (>= 0), or one per pyramid level, coarse first.
        tol: stop when the parameter update's norm is below ``tol`` (the paper's T);
            ``tol=0`` runs exactly ``max_iters`` iterations.
        rho_tol: optional OpenCV-style stop when ``|rho_j - rho_{j-1}| < rho_tol``.
        levels: number of pyramid levels (1 = single scale), or ``"auto"``: as many as
            keep the coarsest template at least ``AUTO_COARSEST_SIDE`` (24) pixels a
            side (1 for a template under 48 px, 3 for 100 px, 4 for 200 px). Each
            coarser level is blurred (sigma = 1 px) and subsampled by 2
            (:func:`ecc_jax.pyramid_down`), the warp carried by
            :func:`ecc_jax.scale_warp`. A coarse level that fails or lowers rho hands
            its start warp on to the next.
        blur_sigma: Gaussian prefilter of both images on every level, in pixels of
            that level (0 = none), or ``"auto"``: none on the finest level (its
            accuracy is the unblurred images') and ``COARSE_BLUR_SIGMA`` (1 px) on the
            coarse levels (a wider basin). ``levels=1, blur_sigma=0`` is the paper's
            algorithm exactly; with ``levels=1`` ``"auto"`` is the same.
        interpolation: ``"linear"`` or ``"cubic"`` (Keys, a = -0.5).
        history: also return ``warps`` and ``rhos`` after every iteration (finest level).
        solver: with ``method="optimistix"``, an optimistix least-squares solver
            instance (default ``optimistix.LevenbergMarquardt`` whose own
            criterion is off, so ``tol``/``rho_tol`` decide; a solver's ``rtol``/``atol``
            test also stops the loop). Must be None for the other methods.
        adjoint: how ``warp``, ``params`` and ``rho`` are differentiated (forward and
            reverse mode): ``"implicit"`` by the implicit function theorem at the finest
            level's fixed point (memory independent of the iteration count; a failed
            pair gets a zero gradient), or ``"unrolled"`` through a fixed-length
            ``lax.scan`` over ``max_iters`` iterations with finished pairs frozen.

    Returns:
        An :class:`~ecc_jax.Alignment` with ``warp``, ``params``, ``rho``,
        ``iterations``, ``status`` (and ``converged``), per-level statistics
        ``level_iterations``, ``level_status``, ``level_rho``, and with ``history=True``
        ``warps`` and ``rhos``.

    Raises:
        TypeError, ValueError: for wrong types, shapes, ranks, channel counts or unknown
            options, at call (trace) time, naming the argument.
    """
    t = as_image(template, "template")
    i = as_image(image, "image")
    check_channels(t, i)
    dtype = np.result_type(t.dtype, i.dtype)
    # A solver may hold arrays: they are traced, the rest of it is part of the static config.
    solver_arrays, solver_static = eqx.partition(_check_solver(solver, method), eqx.is_array)
    n_levels = _check_levels(levels, t.shape[:2])
    config = Config(
        motion=get_motion(motion),
        method=_check_choice(method, "method", METHODS),
        max_iters=_check_max_iters(max_iters, n_levels),
        blur_sigma=_check_blur_sigma(blur_sigma, n_levels),
        interpolation=_check_interpolation(interpolation),
        history=bool(history),
        adjoint=_check_choice(adjoint, "adjoint", ADJOINTS),
        solver=solver_static,
        search=isinstance(init, str) and init == "search",
    )
    W0 = _check_init(init, dtype)
    tol = _check_nonnegative(tol, "tol", concrete=False)
    rho_tol = -1.0 if rho_tol is None else _check_nonnegative(rho_tol, "rho_tol", concrete=False)
    return _align_core(
        cast(t, dtype),
        cast(i, dtype),
        _check_mask(template_mask, t.shape[:2], "template_mask"),
        _check_mask(image_mask, i.shape[:2], "image_mask"),
        W0,
        cast(tol, dtype),
        cast(rho_tol, dtype),
        solver_arrays,
        config=config,
    )


def align_batch(
    templates,
    images,
    *,
    init=None,
    template_mask=None,
    image_mask=None,
    batch_size: int | None = None,
    **options,
) -> Alignment:
    """:func:`align` over a leading batch axis, with shared options.

    ``templates`` (B, Ht, Wt[, C]) and ``images`` (B, H, W[, C]) are batched; ``init``
    (B, 3, 3) or (3, 3), and the masks (B, h, w) or (h, w), are batched when they carry
    the extra leading axis and shared otherwise.

    ``batch_size`` pairs at a time are aligned together by ``jax.vmap``; chunks follow
    one another (``jax.lax.map``). The default is the whole batch on an accelerator. On
    the CPU it is 16 where the method's step is one pass of the compiled kernel
    (``fa-ecc`` and ``fa-lk`` with bilinear sampling, :mod:`ecc_jax.gram`): a chunk's
    pairs then share one kernel call per iteration (its threads kept busy; a pair that
    has stopped costs next to nothing), measured 1.1-1.5x faster per pair than one at a
    time. Otherwise it is 1: pairs aligned one after another stay in cache and each stops
    after its own iterations, 2-2.5x faster than a ``vmap`` of the pure-JAX steps.
    The results agree up to floating-point rounding (< 1e-4 px in float32).

    Compiled once per static configuration and shapes: a call with new images, init,
    masks, ``tol`` or ``rho_tol`` of the same shapes reuses the compiled program.

    Returns:
        An :class:`Alignment` whose fields have a leading axis B.
    """
    templates, images = jnp.asarray(templates), jnp.asarray(images)
    if templates.ndim not in (3, 4) or images.ndim != templates.ndim:
        raise ValueError(
            "templates and images must be batches (B, H, W) or (B, H, W, C) of equal rank, "
            f"got shapes {templates.shape} and {images.shape}"
        )
    B = templates.shape[0]
    if images.shape[0] != B:
        raise ValueError(
            f"templates and images must have the same batch size, got {B} and {images.shape[0]}"
        )
    if batch_size is None:
        batch_size = _default_batch_size(B, options)
    batch_size = _check_int(batch_size, "batch_size", minimum=1)
    per_pair = {"template": templates, "image": images}
    shared = _shared_options(options)
    maybe_batched = {"init": init, "template_mask": template_mask, "image_mask": image_mask}
    for name, value in maybe_batched.items():
        batched = value is not None and not isinstance(value, str) and jnp.ndim(value) == 3
        (per_pair if batched else shared)[name] = value
    return _align_batch(per_pair, shared, batch_size)


@eqx.filter_jit
def _align_batch(per_pair: dict, shared: dict, batch_size: int) -> Alignment:
    """:func:`align` of each pair of ``per_pair`` (leading axis B) with the ``shared`` options.

    Compiled once per static configuration: the array leaves of both dicts are traced;
    the rest (the options, ``batch_size``, which of init and the masks are batched) is
    the cache key. (Outside a jit, a ``lax.map`` of a fresh closure is traced and compiled
    again at every call.)
    """

    def run(pair):
        return align(**pair, **shared)

    if batch_size >= per_pair["template"].shape[0]:
        return jax.vmap(run)(per_pair)
    return jax.lax.map(run, per_pair, batch_size=None if batch_size == 1 else batch_size)


def _shared_options(options: dict) -> dict:
    """``align_batch``'s shared options, checked for :func:`_align_batch`'s cache key.

    ``tol`` and ``rho_tol`` are validated and made arrays: traced, so a new value does
    not compile again. Every other option's non-array leaves must be hashable.
    """
    options = dict(options)
    for name in ("tol", "rho_tol"):
        if options.get(name) is not None:
            options[name] = jnp.asarray(_check_nonnegative(options[name], name, concrete=False))
    for name, value in options.items():
        try:
            hash(tuple(jax.tree.leaves(eqx.filter(value, eqx.is_array, inverse=True))))
        except TypeError:
            raise TypeError(
                f"{name} must be an array or a hashable (static) value, got {value!r}"
            ) from None
    return options


def _default_batch_size(B: int, options: dict) -> int:
    """``align_batch``'s default ``batch_size`` (its docstring says why)."""
    if jax.default_backend() != "cpu":
        return B
    defaults = inspect.signature(align).parameters
    method = METHODS.get(options.get("method", defaults["method"].default))
    interpolation = options.get("interpolation", defaults["interpolation"].default)
    kernel = method is not None and method.gram_pass and interpolation == "linear"
    return 16 if kernel and kernel_available() else 1


# ----------------------------------------------------------------------------- validation
def _check_choice(value, name: str, choices) -> str:
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name} must be one of {sorted(choices)}, got {value!r}")
    return value


def _check_solver(solver, method: str):
    if method != "optimistix":
        if solver is not None:
            raise ValueError(f"solver is only used with method='optimistix'; got method={method!r}")
        return None
    if solver is None:
        return least_squares.default_solver()
    if not isinstance(solver, optx.AbstractLeastSquaresSolver):
        raise TypeError(
            "solver must be an optimistix least-squares solver instance "
            f"(e.g. optimistix.LevenbergMarquardt(rtol=1e-8, atol=1e-8)), got {solver!r}"
        )
    return solver


def _check_interpolation(interpolation) -> str:
    check_interpolation(interpolation)
    return interpolation


def _check_int(value, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return value


def auto_levels(template_shape: tuple[int, int]) -> int:
    """``levels="auto"``: halve while the coarsest side stays >= ``AUTO_COARSEST_SIDE``."""
    return 1 + max(int(math.log2(min(template_shape) / AUTO_COARSEST_SIDE)), 0)


def _check_levels(levels, template_shape: tuple[int, int]) -> int:
    if isinstance(levels, str) and levels == AUTO:
        return auto_levels(template_shape)
    levels = _check_int(levels, "levels", minimum=1)
    coarsest = min(template_shape) / 2 ** (levels - 1)
    if coarsest < 4:
        raise ValueError(
            f"levels={levels} is too many for a {template_shape[0]}x{template_shape[1]} template: "
            "the coarsest level must keep at least 4 pixels a side"
        )
    return levels


def _check_blur_sigma(blur_sigma, levels: int) -> tuple[float, ...]:
    """The prefilter of every level, coarse first."""
    if isinstance(blur_sigma, str) and blur_sigma == AUTO:
        return (COARSE_BLUR_SIGMA,) * (levels - 1) + (0.0,)
    return (_check_nonnegative(blur_sigma, "blur_sigma"),) * levels


def _check_max_iters(max_iters, levels: int) -> tuple[int, ...]:
    if isinstance(max_iters, tuple | list):
        if len(max_iters) != levels:
            raise ValueError(
                f"max_iters must be an integer or a tuple of {levels} integers (one per level), "
                f"got {max_iters!r}"
            )
        return tuple(_check_int(m, "max_iters", minimum=0) for m in max_iters)
    return (_check_int(max_iters, "max_iters", minimum=0),) * levels


def _check_nonnegative(value, name: str, concrete: bool = True):
    if isinstance(value, jax.core.Tracer) and not concrete:
        return value
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a non-negative number, got {value!r}") from None
    if not number >= 0:
        raise ValueError(f"{name} must be a non-negative number, got {value!r}")
    return number


def _check_mask(mask, shape: tuple[int, int], name: str) -> Array | None:
    """None, or the mask as booleans of ``shape`` (checked before the pyramid coarsens it)."""
    return None if mask is None else as_mask(mask, shape, name)


def _check_init(init, dtype) -> Float[Array, "3 3"]:
    if init is None or (isinstance(init, str) and init == "search"):
        return np.eye(3, dtype=dtype)
    if isinstance(init, str):
        raise ValueError(f"init must be None, 'search' or a 3x3 / 2x3 warp matrix, got {init!r}")
    return cast(as_warp(init, "init"), dtype)


# ----------------------------------------------------------------------------- the core
class Inputs(NamedTuple):
    """The traced inputs of one alignment (what gradients flow back to)."""

    template: Float[Array, "Ht Wt C"]
    image: Float[Array, "H W C"]
    template_mask: Array | None
    image_mask: Array | None
    W0: Float[Array, "3 3"]
    tol: Float[Array, ""]
    rho_tol: Float[Array, ""]
    solver_arrays: Any  # the array part of an optimistix solver, or None


@partial(jax.jit, static_argnames="config")
def _align_core(*inputs, config: Config) -> Alignment:
    """The whole alignment; with ``adjoint="implicit"`` its warp and rho carry the
    implicit-function-theorem derivative of the finest level's solution."""
    inputs = Inputs(*inputs)
    if config.adjoint == "unrolled":
        return _align_levels(inputs, config)
    adjoint = optx.ImplicitAdjoint(linear_solver=lx.SVD())
    (params, rho), result = adjoint.apply(_primal, _rewrite, (inputs, config), _TAGS)
    warp = config.motion.matrix(params)
    return eqx.tree_at(lambda r: (r.warp, r.params, r.rho), result, (warp, params, rho))


def _primal(inputs):
    """``(root, residual)`` for :func:`optimistix.ImplicitAdjoint`: ``((params, rho), result)``.

    (``inputs`` is ``(Inputs, Config)`` with optimistix's while_loop appended.)
    """
    inputs, config = inputs[:2]
    result = _align_levels(inputs, config)
    return (result.params, result.rho), result


def _rewrite(root, result: Alignment, inputs):
    """Zero at the solution: the method's fixed-point displacement and rho's definition.

    With ``F(params, rho; template, image)`` zero at the returned values, the implicit
    function theorem gives their derivatives, ``-(dF/droot)^-1 dF/dinputs``; rho's row
    makes its derivative the total one (through the warp and directly). A pair that
    failed (NONFINITE, DEGENERATE, NO_OVERLAP) gets ``F = root - returned``: a zero
    derivative, never NaN.
    """
    (inputs, config), (params, rho) = inputs[:2], root
    ok = result.status <= Status.MAX_ITERS
    # Reverse mode sends zero cotangents into the branch ``where`` drops; they stay zero
    # only if that branch is finite, so a failed pair evaluates it on a stand-in problem.
    images, p = _stand_in_unless(ok, _finest(inputs), params, config)
    problem = _problem(images, config, level=0)
    displacement = METHODS[config.method].fixed_point_map(problem, config, p) - p
    rho_gap = rho - _rho_at(problem, config, p)[0]
    return (
        jnp.where(ok, displacement, params - result.params),
        jnp.where(ok, rho_gap, rho - result.rho),
    )


def _stand_in_unless(ok, images, params, config: Config):
    """``(images, params)``, or where not ``ok`` a textured pair aligned at the identity."""
    template, image, template_mask, image_mask = images
    identity = config.motion.identity_params(params.dtype)
    template = jnp.where(ok, template, _texture(template.shape, template.dtype))
    image = jnp.where(ok, image, _texture(image.shape, image.dtype))
    template_mask = None if template_mask is None else jnp.where(ok, template_mask, True)
    image_mask = None if image_mask is None else jnp.where(ok, image_mask, True)
    return (template, image, template_mask, image_mask), jnp.where(ok, params, identity)


def _texture(shape, dtype):
    """A smooth pattern with gradients in every direction, (H, W, C)."""
    y, x = jnp.meshgrid(
        jnp.arange(shape[0], dtype=dtype), jnp.arange(shape[1], dtype=dtype), indexing="ij"
    )
    pattern = jnp.sin(0.3 * x) + jnp.cos(0.23 * y) + 0.5 * jnp.sin(0.11 * (x + 2 * y))
    return jnp.broadcast_to(pattern[..., None], shape)


def _finest(inputs: Inputs):
    return inputs.template, inputs.image, inputs.template_mask, inputs.image_mask


def _problem(level_images, config: Config, level: int) -> Problem:
    """One pyramid level's :class:`Problem` (level 0 is the finest)."""
    method = METHODS[config.method]
    return build_problem(
        *level_images,
        blur_sigma=config.blur_sigma[config.levels - 1 - level],
        trim_blurred_border=level == 0,
        interpolation=config.interpolation,
        image_gradients_needed=method.image_gradients,
        template_gradients_needed=method.template_gradients,
    )


def _align_levels(inputs: Inputs, config: Config) -> Alignment:
    """Coarse to fine: search (optionally), then iterate the method on every level."""
    config = dataclasses.replace(config, solver=eqx.combine(inputs.solver_arrays, config.solver))
    motion, method = config.motion, METHODS[config.method]
    W0 = inputs.W0
    finite_init = jnp.all(jnp.isfinite(W0))
    pyramid = _pyramid(*_finest(inputs), config.levels)
    if config.search:
        W0 = _searched_translation(pyramid[-1], 2.0 ** (config.levels - 1))
    params = motion.params(jnp.where(finite_init, W0, jnp.eye(3, dtype=W0.dtype)))
    results = []
    for level, level_images in reversed(list(enumerate(pyramid))):
        problem = _problem(level_images, config, level)
        scale = 2.0**level
        start = motion.params(scale_warp(motion.matrix(params), 1 / scale))
        result, rho_start = _solve(
            problem,
            method,
            config,
            start,
            finite_init,
            config.max_iters[config.levels - 1 - level],
            inputs.tol * (1 if level == 0 else COARSE_TOL_FACTOR),
            inputs.rho_tol,
            history=config.history and level == 0,
        )
        results.append(result)
        if level > 0:
            # A coarse level that failed or lowered rho hands its start on to the next level.
            kept = (result.status <= Status.MAX_ITERS) & ~(result.rho < rho_start)
            params = jnp.where(kept, result.params, start)
            params = motion.params(scale_warp(motion.matrix(params), scale))
    return _with_level_statistics(results)


def _searched_translation(coarsest, scale: float) -> Float[Array, "3 3"]:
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


def _pyramid(template, image, template_mask, image_mask, levels: int):
    """[(template, image, template_mask, image_mask)] from fine (level 0) to coarse."""
    pyramid = [(template, image, template_mask, image_mask)]
    for _ in range(levels - 1):
        t, i, tm, im = pyramid[-1]
        t, tm_coarse = pyramid_down(t, tm)
        i, im_coarse = pyramid_down(i, im)
        pyramid.append((t, i, None if tm is None else tm_coarse, None if im is None else im_coarse))
    return pyramid


def _solve(
    problem: Problem,
    method: Method,
    config: Config,
    params0,
    finite_init,
    max_iters: int,
    tol,
    rho_tol,
    history: bool,
) -> tuple[Alignment, Float[Array, ""]]:
    """Iterate ``method``'s step from ``params0`` on one level; the loop and its stopping rule.

    Returns the level's result and rho at ``params0`` (NaN if no step ran).
    """
    motion = config.motion
    data, carry0 = method.prepare(problem, config, params0)
    dtype = params0.dtype

    def body(state: LoopState) -> LoopState:
        active = state.status == RUNNING
        live = problem
        if config.adjoint != "unrolled":  # (the unrolled loop is differentiated: keep it smooth)
            # A finished pair of a vmapped batch keeps stepping (the result is dropped
            # below); seeing no valid pixel, its step costs next to nothing in the kernel.
            live = problem._replace(template_valid=problem.template_valid & active)
        out = method.step(live, data, config, state.params, state.carry)
        ok = active & ((out.status == RUNNING) | (out.status == Status.CONVERGED))
        stalled = (out.dp_norm < tol) | (jnp.abs(out.rho - state.rho) < rho_tol)
        stalled = stalled | (out.status == Status.CONVERGED)
        status = jnp.where(
            ~active,
            state.status,
            jnp.where(ok, jnp.where(stalled, Status.CONVERGED, RUNNING), out.status),
        )
        params = jnp.where(ok, out.params, state.params)
        carry = jax.tree.map(lambda new, old: jnp.where(ok, new, old), out.carry, state.carry)
        iterations = state.iterations + ok.astype(jnp.int32)
        warps, rhos = state.warps, state.rhos
        if history:
            idx = state.iterations
            rhos = rhos.at[idx].set(jnp.where(active, out.rho, rhos[idx]))
            warps = warps.at[idx + 1].set(jnp.where(ok, motion.matrix(params), warps[idx + 1]))
        return LoopState(
            params,
            carry,
            iterations,
            status.astype(jnp.int32),
            jnp.where(active, out.rho, state.rho),
            jnp.where(active & (state.iterations == 0), out.rho, state.start_rho),
            warps,
            rhos,
        )

    J = max_iters + 1
    state = LoopState(
        params=params0,
        carry=carry0,
        iterations=jnp.zeros((), jnp.int32),
        status=jnp.where(finite_init, RUNNING, Status.NONFINITE).astype(jnp.int32),
        rho=jnp.asarray(jnp.inf, dtype),
        start_rho=jnp.asarray(jnp.nan, dtype),
        warps=jnp.broadcast_to(motion.matrix(params0), (J, 3, 3)) if history else None,
        rhos=jnp.full((J,), jnp.nan, dtype) if history else None,
    )
    if config.adjoint == "unrolled":
        state, _ = jax.lax.scan(lambda s, _: (body(s), None), state, length=max_iters)
    else:
        state = jax.lax.while_loop(
            lambda s: (s.status == RUNNING) & (s.iterations < max_iters), body, state
        )
    return _finish(problem, config, state, history), state.start_rho


def _rho_at(problem: Problem, config: Config, params) -> tuple[Float[Array, ""], Int[Array, ""]]:
    """rho at ``params`` (NaN where undefined) and the number of valid pixels."""
    return correlation_at(problem, config.motion, params, config.interpolation)


def _finish(problem: Problem, config: Config, state: LoopState, history: bool):
    """Final rho at the returned warp, the final status, and the filled-in history."""
    motion = config.motion
    warp = motion.matrix(state.params)
    rho, n_valid = _rho_at(problem, config, state.params)
    ended = (state.status == RUNNING) | (state.status == Status.CONVERGED)
    status = jnp.where(state.status == RUNNING, Status.MAX_ITERS, state.status)
    trouble = jnp.where(n_valid < motion.n_params + 2, Status.NO_OVERLAP, Status.NONFINITE)
    status = jnp.where(ended & ~jnp.isfinite(rho), trouble, status).astype(jnp.int32)
    warps, rhos = None, None
    if history:
        idx = jnp.arange(state.rhos.shape[0])
        after = idx[:, None, None] > state.iterations
        warps = jnp.where(after, warp, state.warps)
        rhos = jnp.where(idx >= state.iterations, rho, state.rhos)
    return Alignment(warp, state.params, rho, state.iterations, status, warps, rhos)
