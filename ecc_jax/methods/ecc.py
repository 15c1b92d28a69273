"""The ECC iterations: forward additive (FA-ECC, Table I) and inverse compositional (IC-ECC).

Both maximise the linearised correlation of eq. (9),

    rho(dp) = a^T (b + G dp) / ||b + G dp||,

with ``a`` a unit, zero-mean vector, ``b`` zero-mean and ``G`` the column-zero-mean
Jacobian of ``b`` (everything over the valid pixels), in closed form by Theorem I:

* if ``a^T b > a^T P_G b`` (eq. 16): ``dp = H^-1 (lambda G^T a - G^T b)`` with
  ``lambda = (||b||^2 - b^T P_G b) / (a^T b - a^T P_G b)``, the maximiser of eq. (13);
* otherwise (eq. 17) the same form with ``lambda = max(lambda_1, lambda_2)`` of
  Lemma I (eq. 18): ``lambda_1 = sqrt(b^T P_G b / a^T P_G a)`` raises rho above its
  current value, ``lambda_2 = (a^T P_G b - a^T b) / a^T P_G a`` makes it non-negative,

where ``H = G^T G`` and ``P_G = G H^-1 G^T``. (The plain-text copy of the paper writes
``i_r^T P_G i_w`` in the quadratic terms of eqs. 9, 16, 18 and 19; Theorem I, eq. 13,
and the proof of Lemma I, eq. 20, fix them as the ``b^T P_G b`` used here.)

FA-ECC: ``a`` is the template, ``b`` the warped image, ``G`` its Jacobian at the
current warp (eq. 7), and ``p <- p + dp``. IC-ECC (Sec. III-C): the roles swap,
``a`` is the warped image, ``b`` the template and ``G`` the template's Jacobian at the
identity, computed once; the update is ``W(p) <- W(p) o W(dp)^-1``.

Both are :class:`~ecc_jax.methods.AbstractMethod` classes, :class:`FaEcc` and
:class:`IcEcc`, and both take every sum of a step from one Gram pass
(:func:`step_gram`, the compiled kernel on the CPU). FA-ECC's step is one
:class:`AbstractForwardAdditive` step, shared with FA-LK (``lk.py``), which differs only
in its perturbation rule; SIC (``lk.py``) shares IC-ECC's pass.
"""

from __future__ import annotations

import abc
import math
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ..gram import centred_sums, forward_gram
from ..objective import Problem, correlation_of_sums, eps, masked_mean, no_variance
from ..results import RUNNING
from .base import (
    AbstractMethod,
    Config,
    Correlation,
    SpdSolver,
    StepOutput,
    step_status,
    template_jacobian,
)

__all__ = [
    "AbstractForwardAdditive",
    "FaEcc",
    "GramData",
    "IcEcc",
    "Relaxation",
    "ecc_perturbation",
    "gram_correlation",
    "forward_sums",
    "gram_data",
    "image_mean",
    "relaxation_factor",
    "step_gram",
]


def projections(G_a: Float[Array, " N"], G_b: Float[Array, " N"], hessian: SpdSolver):
    """``(H^-1 G^T a, H^-1 G^T b, a^T P_G a, a^T P_G b, b^T P_G b)`` for ``P_G = G H^-1 G^T``."""
    Hinv_a, Hinv_b = hessian.solve(G_a), hessian.solve(G_b)
    return Hinv_a, Hinv_b, G_a @ Hinv_a, G_a @ Hinv_b, G_b @ Hinv_b


def ecc_perturbation(
    a_dot_b: Float[Array, ""],
    b_norm2: Float[Array, ""],
    G_a: Float[Array, " N"],
    G_b: Float[Array, " N"],
    hessian: SpdSolver,
) -> tuple[Float[Array, " N"], Bool[Array, ""]]:
    """The closed-form ECC perturbation: eq. (16), or eqs. (17)-(18) with Lemma I's lambda.

    Args:
        a_dot_b: ``a^T b`` for the unit zero-mean ``a`` and zero-mean ``b``.
        b_norm2: ``||b||^2``.
        G_a: ``G^T a`` (N,).
        G_b: ``G^T b`` (N,).
        hessian: the factored ``G^T G``.

    Returns:
        ``dp`` (N,), and whether it is well defined (False when eq. 17 is needed but
        ``a^T P_G a = 0``: the Jacobian cannot move rho at all).
    """
    Hinv_a, Hinv_b, aPa, aPb, bPb = projections(G_a, G_b, hessian)
    maximum_exists = a_dot_b > aPb  # Theorem I, first case
    lam_max = (b_norm2 - bPb) / jnp.where(maximum_exists, a_dot_b - aPb, 1)
    safe_aPa = jnp.where(aPa > 0, aPa, 1)
    lam_1 = jnp.sqrt(jnp.maximum(bPb, 0) / safe_aPa)
    lam_2 = (aPb - a_dot_b) / safe_aPa
    lam = jnp.where(maximum_exists, lam_max, jnp.maximum(lam_1, lam_2))
    return lam * Hinv_a - Hinv_b, maximum_exists | (aPa > 0)


# ----------------------------------------------------------------------------- one step, shared
def closed_form_update(
    sums: Correlation, perturbation
) -> tuple[Float[Array, " N"], Float[Array, ""], Int[Array, ""]]:
    """The perturbation of ``b + G dp`` towards ``a``: (dp, rho, status).

    ``perturbation(a_dot_b, b_norm2, G_a, G_b, hessian) -> (dp, defined)`` picks the
    update from the projections of the unit ``a``: :func:`ecc_perturbation`
    maximises corr(a, b + G dp).
    """
    a_norm = jnp.sqrt(jnp.maximum(sums.a_norm2, 0))
    to_unit = 1 / jnp.where(a_norm > 0, a_norm, 1)  # a_hat = a / ||a|| (zero stays zero)
    b_norm2 = jnp.maximum(sums.b_norm2, 0)
    hessian = SpdSolver.of(sums.hessian)
    a_dot_b = sums.a_dot_b * to_unit
    dp, defined = perturbation(a_dot_b, b_norm2, sums.G_a * to_unit, sums.G_b, hessian)
    rho = correlation_of_sums(sums.a_dot_b, sums.a_norm2, b_norm2)
    degenerate = sums.flat | ~hessian.ok | ~defined
    status = step_status(dp.shape[0], sums.n_valid, sums.finite, degenerate, dp)
    return dp, rho, status


# ----------------------------------------------------------------------------- the Gram pass
class GramData(NamedTuple):
    """What the Gram steps precompute: the pass's given columns, and offsets that keep its
    one-pass sums exact.

    The sums of a step come from raw moments of ``x - offset``; an offset near the mean
    avoids the cancellation of float32 moments about zero. Any offset gives the same
    result in exact arithmetic, so they carry no gradient.

    Attributes:
        columns: (C, P, K) the given columns of :func:`ecc_jax.gram.forward_gram`:
            the template minus ``template_offset`` (P = 1) for the forward steps; the
            template's steepest-descent images at the identity, then that template
            column (P = N + 1), for the inverse ones.
        template_offset: (C,) the template's mean over its valid pixels.
        image_offset: (C,) the image's mean over its valid pixels (:func:`image_mean`).
    """

    columns: Float[Array, "C P K"]
    template_offset: Float[Array, " C"]
    image_offset: Float[Array, " C"]


def gram_data(problem: Problem, template_jacobian: Array | None = None) -> GramData:
    """:class:`GramData`; ``template_jacobian`` (K, C, N) for the inverse steps. The image's
    offset is the mean of its valid pixels (:func:`image_mean`: no Gram pass)."""
    t_offset = _offset(masked_mean(problem.template, problem.template_valid))
    template = (problem.template - t_offset).T[:, None]
    i_offset = _offset(image_mean(problem))
    if template_jacobian is not None:
        template = jnp.concatenate([jnp.transpose(template_jacobian, (1, 2, 0)), template], 1)
    return GramData(template, t_offset, i_offset)


MEAN_SAMPLES = 4096  # about as many of the image's pixels give its offset


def image_mean(problem: Problem) -> Float[Array, " C"]:
    """(C,) the mean of the image's valid pixels (those an interpolation tap may use), from
    about ``MEAN_SAMPLES`` of them on a regular lattice: an offset need only be near the
    mean of what the passes sum (0 where no lattice pixel is valid)."""
    H, W, C = problem.image.shape
    stride = max(1, math.ceil(math.sqrt(H * W / MEAN_SAMPLES)))
    pixels = problem.image[::stride, ::stride].reshape(-1, C)
    if problem.image_valid is None:
        return pixels.mean(axis=0)
    return masked_mean(pixels, problem.image_valid[::stride, ::stride].ravel())


def _offset(mean: Float[Array, " C"]) -> Float[Array, " C"]:
    """A mean as an offset: no gradient, and 0 where it is not finite (a non-finite
    offset would poison every sum; 0 is as exact, only less accurate)."""
    mean = jax.lax.stop_gradient(mean)
    return jnp.where(jnp.isfinite(mean), mean, 0)


def step_gram(
    problem: Problem, data: GramData, config: Config, p, image_jacobian: bool, active=True
) -> Float[Array, "C M M"]:
    """The Gram matrices of ``[G, t, i, 1]`` at ``W(p)``, in one pass over the pixels:
    ``G`` the image's Jacobian (``image_jacobian``, the forward steps: P = 1) or the
    template's (the given columns, P = N + 1); either way ``G`` is columns ``:N``, ``t``
    column N, ``i`` N + 1. A method passes its ``image_gradients``."""
    return forward_gram(
        problem,
        data.columns,
        data.image_offset,
        config.motion,
        p,
        config.interpolation,
        jacobian=image_jacobian,
        active=active,
    )


def gram_correlation(gram: Float[Array, "C M M"], data: GramData, N: int) -> Correlation:
    """Step S1-S2 of Table I from :func:`step_gram`: the sums of ``a`` = template,
    ``b`` = warped image (:meth:`Correlation.swapped` for the inverse roles).

    All of them are entries of the Gram matrix (per channel, zero on invalid pixels,
    ``t`` and ``i`` about their offsets), centred afterwards (``n`` and the column sums
    are its last row): one pass over the pixels instead of one per statistic.
    """
    centred, raw, n = centred_sums(gram)
    t, i = N, N + 1
    flat = _flat(centred[t, t], raw[t, t], n, data.template_offset) | _flat(
        centred[i, i], raw[i, i], n, data.image_offset
    )
    return Correlation(
        hessian=centred[:N, :N],
        G_a=centred[:N, t],
        G_b=centred[:N, i],
        a_dot_b=centred[t, i],
        a_norm2=centred[t, t],
        b_norm2=centred[i, i],
        n_valid=n,
        finite=jnp.all(jnp.isfinite(gram)),
        flat=flat,
    )


def _flat(centred2, raw2, n, offset) -> Bool[Array, ""]:
    """:func:`~ecc_jax.objective.no_variance` of ``centred2 = ||x - mean||^2`` from the
    one-pass ``raw2 = ||x - offset||^2``, allowing for the cancellation in
    ``raw2 - n (mean - offset)^2``."""
    tiny = 100 * eps(raw2)
    scale2 = raw2 / jnp.maximum(n, 1) + jnp.max(offset * offset)
    return no_variance(centred2, n, scale2, rounding2=tiny * raw2)


def forward_sums(
    problem: Problem, config: Config, params, data: GramData | None = None, active=True
) -> Correlation:
    """The forward step's sums at ``params`` (``a`` the template, ``b`` the warped image,
    ``G`` its Jacobian), in one Gram pass; ``data`` the forward steps' :func:`gram_data`
    where already made; ``active`` as :func:`step_gram`'s."""
    data = gram_data(problem) if data is None else data
    gram = step_gram(problem, data, config, params, True, active)
    return gram_correlation(gram, data, config.motion.n_params)


# ----------------------------------------------------------------------------- relaxed steps
# Where the closed-form step over- or undershoots the error by a steady gain k (the
# linearisation's slope off by that factor, as on pixel-scale texture), the iteration
# converges linearly, each step (1 - k) times the one before; the step scaled by 1 / k
# lands near the fixed point. k is measured from the ratio of successive steps: its first
# estimate is used at once, a later one while it agrees with the one before; only where
# the steps do not already shrink fast (or the step before was relaxed), and k is near 1.
RATIO_AGREEMENT = 0.1  # two successive gain estimates this close: a steady gain
RELAXATION_ONSET = 0.15  # a step ratio |q| below this converges fast enough unrelaxed
MAX_CORRECTED_GAIN = 2.0  # a gain corrected only within (1 / this, this)


class Relaxation(NamedTuple):
    """What the relaxed steps carry: the last step applied (N,), its factor, and the gain
    it measured (NaN before the second step)."""

    step: Float[Array, " N"]
    factor: Float[Array, ""]
    gain: Float[Array, ""]

    @classmethod
    def start(cls, params0: Float[Array, " N"]) -> Relaxation:
        nan = jnp.asarray(jnp.nan, params0.dtype)
        return cls(jnp.zeros_like(params0), jnp.ones_like(nan), nan)


def relaxation_factor(dp: Float[Array, " N"], last: Relaxation) -> tuple[Array, Relaxation]:
    """The factor ``omega`` of the step ``dp`` after ``last``, and the next carry.

    With the error ``e`` before the last step ``s = omega' dp'`` and steps ``dp = -k e``,
    the ratio ``q`` of ``dp`` to ``s`` (its component along ``s``) is ``1 / omega' - k``:
    ``k`` follows. ``omega = 1 / k`` where ``k`` is the first estimate or agrees with the
    one before within ``RATIO_AGREEMENT``, ``|q| > RELAXATION_ONSET`` or the last step
    was relaxed (then ``q`` is what that step left, not a rate of convergence), and ``k``
    is within ``MAX_CORRECTED_GAIN`` of 1 either way; else 1. No gradient flows through it.
    """
    s2 = last.step @ last.step
    q = jnp.where(s2 > 0, (dp @ last.step) / jnp.where(s2 > 0, s2, 1), jnp.nan)
    gain = 1 / last.factor - q
    first = jnp.isnan(last.gain) & ~jnp.isnan(gain)
    steady = first | (jnp.abs(gain - last.gain) < RATIO_AGREEMENT)  # False while gain is NaN
    correctable = (gain > 1 / MAX_CORRECTED_GAIN) & (gain < MAX_CORRECTED_GAIN)
    converging_slowly = (jnp.abs(q) > RELAXATION_ONSET) | (last.factor != 1)
    relax = steady & converging_slowly & correctable
    omega = jax.lax.stop_gradient(jnp.where(relax, 1 / jnp.where(relax, gain, 1), 1))
    return omega, Relaxation(omega * dp, omega, gain)


# ----------------------------------------------------------------------------- forward additive
class AbstractForwardAdditive(AbstractMethod):
    """A forward-additive step (Table I, S1-S4): ``p <- p + dp``, every sum of the step
    from one Gram pass (:func:`step_gram`, :func:`gram_correlation`); subclasses give the
    perturbation rule ``dp`` of the linearised criterion. With ``config.relaxation`` the
    step is scaled by :func:`relaxation_factor` (the carry is a :class:`Relaxation`)."""

    image_gradients: ClassVar[bool] = True
    template_gradients: ClassVar[bool] = False
    gram_step: ClassVar[bool] = True

    @abc.abstractmethod
    def perturbation(
        self, a_dot_b, b_norm2, G_a: Float[Array, " N"], G_b: Float[Array, " N"], hessian
    ) -> tuple[Float[Array, " N"], Bool[Array, ""]]:
        """``(dp, defined)`` from the projections (see :func:`ecc_perturbation`)."""

    def init(self, problem: Problem, config: Config, params0) -> tuple[GramData, Any]:
        carry = Relaxation.start(params0) if config.relaxation else None
        return gram_data(problem), carry

    def step(self, problem, data: GramData, config: Config, p, carry, active) -> StepOutput:
        # A stopped pair's pixels are skipped in the Gram pass: its sums are not needed.
        gram = step_gram(problem, data, config, p, self.image_gradients, active)
        sums = gram_correlation(gram, data, config.motion.n_params)
        dp, rho, status = closed_form_update(sums, self.perturbation)
        omega = 1
        if carry is not None:
            omega, carry = relaxation_factor(dp, carry)
        new_p = config.motion.additive_update(p, omega * dp)
        return StepOutput(new_p, rho, jnp.linalg.norm(dp), status, carry, sums)


# ----------------------------------------------------------------------------- FA-ECC
class FaEcc(AbstractForwardAdditive):
    """FA-ECC (Table I): ``p <- p + dp`` with dp of eqs. (16)-(18)."""

    perturbation = staticmethod(ecc_perturbation)


# ----------------------------------------------------------------------------- IC-ECC
class IcEcc(AbstractMethod):
    """IC-ECC (Sec. III-C): the FA-ECC step with the images' roles swapped, ``a`` the warped
    image, ``b`` the template, ``G`` the template's Jacobian at the identity (computed
    once); ``W(p) <- W(p) o W(dp)^-1``.

    Each step is one Gram pass over the template's precomputed columns and the warped
    image alone (no image gradients): the Hessian, restricted to and centred on the
    pixels valid at the current warp, comes with the other sums."""

    image_gradients: ClassVar[bool] = False
    template_gradients: ClassVar[bool] = True
    gram_step: ClassVar[bool] = True

    def init(self, problem: Problem, config: Config, params0) -> tuple[GramData, None]:
        jacobian = template_jacobian(problem, config.motion)
        return gram_data(problem, jacobian), None

    def step(self, problem, data: GramData, config: Config, p, carry, active) -> StepOutput:
        gram = step_gram(problem, data, config, p, self.image_gradients, active)
        sums = gram_correlation(gram, data, config.motion.n_params).swapped()
        dp, rho, status = closed_form_update(sums, ecc_perturbation)
        new_p = config.motion.inverse_compositional_update(p, jnp.where(status == RUNNING, dp, 0))
        return StepOutput(new_p, rho, jnp.linalg.norm(dp), status)
