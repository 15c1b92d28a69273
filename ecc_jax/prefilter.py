"""The finest level's prefilter, chosen from the data: ``blur_sigma="auto"``.

Why a prefilter at all. Real frames are views of a scene, each at its own sub-pixel
position (the camera samples it there; a simulator interpolates it there). Resampling the
image at the warped template grid interpolates it once more, so at the true warp the
warped image is not the template: bilinear interpolation at a fraction ``f`` of a pixel
damps the scene's detail near the Nyquist frequency by ``|1 - 2f|`` and shifts its phase
by other than ``f`` pixels, and the template and the warped image carry different such
errors. On pixel-scale detail (the static texture of calcium imaging, grain, edges) this
mismatch pulls rho's maximum away from the truth, and it makes FA-ECC unstable: its
Jacobian, the central-difference gradient interpolated at the warped points, is up to
1.6x smaller than the warped image's own slope there, and with ECC's gain ``lambda``
(which grows as rho falls) the step overshoots by more than twice, so the iterations
oscillate away from the maximum (benchmarks/RESULTS.md, issue 28, has the experiment).
A Gaussian prefilter of about a pixel removes both: the detail it damps is the detail
interpolation gets wrong.

Why not always. Where the image does reproduce the template under the warp (the paper's
protocol: the template interpolated from the image itself), the prefilter only throws
away information: 2.3 dB of the paper's floor for 0.8 px.

So the finest level runs in stages (:func:`staged`): first with the images prefiltered by
``FINE_BLUR_SIGMA``, then, from that answer ``p_b``, without, where the data at ``p_b``
say the unprefiltered estimate is the better one (:func:`agreement`, :func:`refines`):

* the detail is not at the pixel scale: the prefilter removes less than
  ``1 - 1 / DETAIL_LIMIT`` of the warped image's gradient energy. Where it removes more
  (a static pixel-scale texture, or noise that swamps the detail), the central-difference
  Jacobian misrepresents the slope and the unprefiltered estimate is not the efficient
  one the tests below presume;
* and the two criteria agree: Rao's score statistic of the unprefiltered criterion at
  ``p_b``, ``m = g^T H^-1 g / (N s^2)`` (the squared length of the Gauss-Newton step the
  unprefiltered images ask for, in units of its own noise) is below ``CONSISTENCY_LIMIT``.
  Without mismatch ``m`` is of order 1 (0.9 median, 3.3 at the 99th percentile on the
  paper's protocol); with it, tens to hundreds. Or the unprefiltered images fit each
  other more closely than the prefiltered ones (a noise-free copy, where ``s^2`` is no
  noise to measure ``m`` by: a prefilter always lowers the residual of noise).

The unprefiltered answer is kept where it converges.

Both tests need a Gram pass of the unprefiltered images at ``p_b``, and the stage its own
images and gradients. The template alone can already refuse it (:func:`may_sharpen`):
its own detail ratio, measured on it once, at or above ``DETAIL_LIMIT``. A stack's frames
and a batch sharing one template then skip the stage and its tests as one (the test is
the same for every pair: under ``vmap`` it stays a branch, not a select).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .methods import Config
from .methods.base import Correlation, SpdSolver
from .methods.ecc import forward_sums
from .objective import Problem, erode
from .results import Alignment, Status, select
from .sampling import as_mask, gaussian_blur, image_gradients

__all__ = [
    "CONSISTENCY_LIMIT",
    "DETAIL_LIMIT",
    "FINE_BLUR_SIGMA",
    "Agreement",
    "agreement",
    "may_sharpen",
    "refines",
    "staged",
    "template_detail",
]

FINE_BLUR_SIGMA = 1.0  # px: the prefilter of the finest level's first stage ("auto")
CONSISTENCY_LIMIT = 3.0  # Agreement.score below which a sharper stage may run
DETAIL_LIMIT = 4.0  # Agreement.detail below which a sharper stage may run

# run(blur_sigma, start, runs, tested) -> (the stage's result, rho at its start, its forward
# sums at the result or None); runs False: no step; tested: a StageTest follows
StageRunner = Callable[
    [float, Float[Array, " N"], Bool[Array, ""], bool], tuple[Alignment, Array, Correlation | None]
]
# refine(previous_blur_sigma, blur_sigma, params, sums) -> whether the sharper stage runs from
# params (sums: the previous stage's at params, as its StageRunner gave them, or None)
StageTest = Callable[[float, float, Float[Array, " N"], Correlation | None], Bool[Array, ""]]


class Agreement(NamedTuple):
    """How a sharper criterion sees the answer ``params`` of a prefiltered one (all scalars).

    Attributes:
        score: Rao's score statistic of the sharper criterion at ``params``, per
            parameter (``g^T H^-1 g / (N s^2)``, see :func:`agreement`); +inf where it is
            not defined.
        detail: the warped image's gradient energy, sharp over prefiltered: the traces of
            their Gauss-Newton matrices (about 2 for a photograph, 7-10 for a static
            pixel-scale texture or detail swamped by noise); +inf where not defined.
        sharp_residual: the share of the sharp warped image's variance that the fit
            (template, constant and a Gauss-Newton step) leaves unexplained.
        blurred_residual: the same of the prefiltered images.
    """

    score: Float[Array, ""]
    detail: Float[Array, ""]
    sharp_residual: Float[Array, ""]
    blurred_residual: Float[Array, ""]


def _gauss_newton_fit(sums: Correlation):
    """The least-squares fit of ``b`` by ``alpha a + beta + G dp``: the variance the step
    explains (``g^T H^-1 g``), the residual left, and whether both are defined."""
    a_norm2 = jnp.where(sums.a_norm2 > 0, sums.a_norm2, 1)
    hessian = SpdSolver.of(sums.hessian - jnp.outer(sums.G_a, sums.G_a) / a_norm2)
    g = sums.G_b - sums.G_a * sums.a_dot_b / a_norm2
    explained = g @ hessian.solve(g)
    residual = sums.b_norm2 - sums.a_dot_b**2 / a_norm2 - explained
    defined = hessian.ok & ~sums.flat & sums.finite & (sums.b_norm2 > 0)
    return explained, residual, defined


def agreement(
    sharp: Problem,
    blurred: Problem,
    config: Config,
    params: Float[Array, " N"],
    blurred_sums: Correlation | None = None,
) -> Agreement:
    """:class:`Agreement` of the ``sharp`` pair's criterion with ``params``, the answer on
    ``blurred`` (the same pair prefiltered). Two Gram passes (the kernel on the CPU), one
    where ``blurred_sums`` are given.

    The score: the least-squares fit of the sharp warped image ``b`` by
    ``alpha a + beta + G dp`` (``a`` the template, ``G`` the steepest-descent images of
    eq. 7, over the valid pixels) asks for the step ``dp = H^-1 g``, with ``H`` and ``g``
    the Gauss-Newton matrix and gradient once ``alpha`` and ``beta`` are fitted, and
    leaves the residual variance ``s^2 = (||P b||^2 - g^T H^-1 g) / (K - N - 2)`` over K
    valid pixels; the statistic is ``g^T H^-1 g / (N s^2)``, of order 1 where ``params``
    is within noise of the sharp criterion's own solution.

    Args:
        sharp: the pair, with the image's gradients
            (``build_problem(..., image_gradients_needed=True)``).
        blurred: the same pair prefiltered, with the image's gradients.
        config: the static configuration (motion and interpolation are read).
        params: (N,) the warp parameters to test.
        blurred_sums: optional, the forward step's sums of ``blurred`` at ``params`` (as
            the loop's final pass gives them: :func:`ecc_jax.loop.iterate`).

    Returns:
        The :class:`Agreement`.

    Examples:
        >>> from ecc_jax.methods import Config, FaEcc
        >>> from ecc_jax.objective import build_problem
        >>> from ecc_jax.prefilter import agreement
        >>> from ecc_jax.synthetic import shaky_stack
        >>> frames, true = shaky_stack(2)  # frame 1 = frame 0 seen through true[1]
        >>> sharp, blurred = (build_problem(
        ...     frames[0][..., None], frames[1][..., None], None, None, blur_sigma=b,
        ...     interpolation="linear", image_gradients_needed=True,
        ...     template_gradients_needed=False) for b in (0.0, 1.0))
        >>> motion = ej.get_motion("affine")
        >>> config = Config(motion, FaEcc(), (20,), ((0.0,),), "linear", False, "implicit")
        >>> near = agreement(sharp, blurred, config, motion.params(jnp.asarray(true[1])))
        >>> far = agreement(sharp, blurred, config, motion.identity_params())
        >>> bool(near.score < 3 < far.score), bool(near.detail < 4)
        (True, True)
    """
    N = config.motion.n_params
    sums = forward_sums(sharp, config, params)
    if blurred_sums is None:
        blurred_sums = forward_sums(blurred, config, params)
    explained, residual, sharp_defined = _gauss_newton_fit(sums)
    _, blurred_left, blurred_defined = _gauss_newton_fit(blurred_sums)
    dof = sums.n_valid - N - 2
    s2 = residual / jnp.maximum(dof, 1)
    defined = sharp_defined & (dof > 0) & (s2 > 0)  # an exact fit has no noise to measure
    score = jnp.where(defined, explained / (N * jnp.where(defined, s2, 1)), jnp.inf)
    energy, blurred_energy = jnp.trace(sums.hessian), jnp.trace(blurred_sums.hessian)
    detail_defined = jnp.isfinite(energy) & (blurred_energy > 0)
    detail = jnp.where(
        detail_defined, energy / jnp.where(detail_defined, blurred_energy, 1), jnp.inf
    )
    return Agreement(
        score,
        detail,
        _share(residual, sums.b_norm2, sharp_defined),
        _share(blurred_left, blurred_sums.b_norm2, blurred_defined),
    )


def _share(residual, total, defined) -> Float[Array, ""]:
    """``residual / total``, rounding's negative residuals as 0; inf where not ``defined``."""
    return jnp.where(defined, jnp.maximum(residual, 0) / jnp.where(defined, total, 1), jnp.inf)


def refines(found: Agreement) -> Bool[Array, ""]:
    """Whether the sharper criterion should refine the answer (the module docstring says
    why): detail below ``DETAIL_LIMIT``, and the score below ``CONSISTENCY_LIMIT`` or the
    sharp images fitting more closely than the prefiltered ones.

    Args:
        found: the :class:`Agreement` at the answer.

    Returns:
        A bool scalar.
    """
    agree = (found.score < CONSISTENCY_LIMIT) | (found.sharp_residual < found.blurred_residual)
    return (found.detail < DETAIL_LIMIT) & agree


def template_detail(
    template: Float[Array, "Ht Wt C"],
    template_mask: Bool[Array, "Ht Wt"] | None,
    blurred_sigma: float,
    sharp_sigma: float,
) -> Float[Array, ""]:
    """The template's own detail ratio: its gradient energy (summed over channels)
    prefiltered by ``sharp_sigma`` over that prefiltered by ``blurred_sigma`` (px), over
    its pixels at least ``ceil(2 sigma) + 1`` from its edge and from an invalid pixel
    (+inf where the blurred energy is 0). The counterpart, on the template, of
    :attr:`Agreement.detail` on the warped image: about 2 for a photograph, 7-16 for a
    static pixel-scale texture."""
    valid = as_mask(template_mask, template.shape[:2], "template_mask")
    interior = erode(valid, math.ceil(2 * max(blurred_sigma, sharp_sigma)) + 1, False)
    blur_mask = None if template_mask is None else valid  # none: a plain blur, half the work

    def energy(sigma: float):
        prefiltered = template if sigma == 0 else gaussian_blur(template, sigma, mask=blur_mask)
        gx, gy = image_gradients(prefiltered)
        return jnp.sum(jnp.where(interior[..., None], gx**2 + gy**2, 0))

    sharp, blurred = energy(sharp_sigma), energy(blurred_sigma)
    return jnp.where(blurred > 0, sharp / jnp.where(blurred > 0, blurred, 1), jnp.inf)


def may_sharpen(
    template: Float[Array, "Ht Wt C"],
    template_mask: Bool[Array, "Ht Wt"] | None,
    blurs: tuple[float, ...],
) -> Bool[Array, ""]:
    """Whether a level's stages after the first may run at all: the template's
    :func:`template_detail` between the first two stages' prefilters ``blurs`` is below
    ``DETAIL_LIMIT`` (a bool scalar, a function of the template and its mask only)."""
    return template_detail(template, template_mask, blurs[0], blurs[1]) < DETAIL_LIMIT


def staged(
    blurs: tuple[float, ...],
    run: StageRunner,
    refine: StageTest,
    start: Float[Array, " N"],
    sharper: Bool[Array, ""] | bool = True,
) -> tuple[Alignment, Float[Array, ""]]:
    """One level in stages of decreasing prefilter ``blurs`` (px), each from the last answer.

    The first stage always runs. A later one runs where ``sharper`` holds, the last
    answer is usable and ``refine`` says so, and its answer replaces the last where it
    converged. (Not where it raised rho: FA-ECC's fixed point is not rho's maximum where
    the central-difference Jacobian is not the interpolant's slope, so rho may end a
    little below its start.) ``sharper`` False skips the later stages and their tests in
    a branch (``lax.cond``): under ``vmap`` an unbatched ``sharper`` (e.g.
    :func:`may_sharpen` of a shared template) skips them for the whole batch.

    Args:
        blurs: the stages' prefilters, e.g. ``(FINE_BLUR_SIGMA, 0.0)``.
        run: ``run(blur, start, runs, tested) -> (result, start_rho, sums)``, the level's
            solver on the images prefiltered by ``blur``; ``runs`` False leaves a pair
            without a step; ``tested``: ``refine`` follows, and ``sums`` may spare it a
            pass (the forward step's sums at the result, or None).
        refine: ``refine(previous_blur, blur, params, sums)``, e.g. :func:`refines` of the
            :func:`agreement` of the two stages' problems.
        start: (N,) the level's start.
        sharper: a bool scalar: whether the stages after the first may run.

    Returns:
        The level's result, with ``blur_sigma`` the prefilter of the stage it comes from
        and ``iterations`` the iterations run on the way to its warp; and rho at
        ``start`` (the first stage's).
    """
    result, start_rho, sums = run(blurs[0], start, jnp.asarray(True), len(blurs) > 1)
    chosen = jnp.asarray(blurs[0], result.rho.dtype)

    def later_stages(result: Alignment, chosen, sums):
        for k, (previous, blur) in enumerate(zip(blurs, blurs[1:], strict=False)):
            runs = Status.ok(result.status) & refine(previous, blur, result.params, sums)
            refined, _, sums = run(blur, result.params, runs, k + 2 < len(blurs))
            keep = runs & (refined.status == Status.CONVERGED)
            iterations = result.iterations + refined.iterations
            result = select(keep, eqx.tree_at(lambda r: r.iterations, refined, iterations), result)
            chosen = jnp.where(keep, jnp.asarray(blur, chosen.dtype), chosen)
        return result, chosen

    if len(blurs) > 1:
        result, chosen = jax.lax.cond(
            sharper, later_stages, lambda r, c, _: (r, c), result, chosen, sums
        )
    result = eqx.tree_at(lambda r: r.blur_sigma, result, chosen, is_leaf=lambda x: x is None)
    return result, start_rho
