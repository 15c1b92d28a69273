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
identity, computed once with its Hessian; the update is ``W(p) <- W(p) o W(dp)^-1``.

Both are :class:`~ecc_jax.methods.AbstractMethod` classes, :class:`FaEcc` and
:class:`IcEcc`. FA-ECC's step is one :class:`AbstractForwardAdditive` step, shared
with FA-LK (``lk.py``), which differs only in its perturbation rule.
"""

from __future__ import annotations

import abc
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ..gram import centred_sums, forward_gram
from ..objective import Problem, centre, correlation_of_sums, eps, masked_mean, no_variance
from ..results import RUNNING
from .base import (
    AbstractMethod,
    Config,
    Correlation,
    SpdSolver,
    StepOutput,
    sample_centred,
    step_status,
    template_jacobian,
)

__all__ = ["AbstractForwardAdditive", "FaEcc", "IcEcc", "ecc_perturbation"]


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
        G_a, G_b: ``G^T a`` and ``G^T b`` (N,).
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


# ----------------------------------------------------------------------------- forward additive
class ForwardData(NamedTuple):
    """The forward-additive steps' precomputation: offsets that keep one-pass sums exact.

    The sums of a step come from raw moments of ``x - offset``; an offset near the mean
    avoids the cancellation of float32 moments about zero. Any offset gives the same
    result in exact arithmetic, so they carry no gradient.

    Attributes:
        template: (C, K) the template minus ``template_offset``, channels first.
        template_offset: (C,) the template's mean over its valid pixels.
        image_offset: (C,) the warped image's mean at the level's start warp.
    """

    template: Float[Array, "C K"]
    template_offset: Float[Array, " C"]
    image_offset: Float[Array, " C"]


def forward_data(problem: Problem, config: Config, params0) -> ForwardData:
    """The offsets of :class:`ForwardData`: one pass at the level's start warp."""
    t_offset = _offset(masked_mean(problem.template, problem.template_valid))
    template = (problem.template - t_offset).T
    sums = forward_gram(
        problem,
        template,
        jnp.zeros_like(t_offset),
        config.motion,
        params0,
        config.interpolation,
        jacobian=False,
    )
    i_offset = _offset(sums[:, 2, 1] / jnp.maximum(sums[0, 2, 2], 1))  # the warped image's mean
    return ForwardData(template, t_offset, i_offset)


def _offset(mean: Float[Array, " C"]) -> Float[Array, " C"]:
    """A mean as an offset: no gradient, and 0 where it is not finite (a non-finite
    offset would poison every sum; 0 is as exact, only less accurate)."""
    mean = jax.lax.stop_gradient(mean)
    return jnp.where(jnp.isfinite(mean), mean, 0)


def forward_correlation(
    problem: Problem, data: ForwardData, config: Config, p: Float[Array, " N"], active=True
) -> Correlation:
    """Step S1-S2 of Table I in one pass: the sums of ``a`` = template, ``b`` = warped image.

    All of them are entries of one Gram matrix of the columns ``[G, t, i, 1]`` (per
    channel, zero on invalid pixels, ``t`` and ``i`` about their offsets;
    :func:`ecc_jax.gram.forward_gram`), centred afterwards (``n`` and the column sums
    are its last row): one pass over the pixels instead of one per statistic.
    """
    motion = config.motion
    gram = forward_gram(
        problem, data.template, data.image_offset, motion, p, config.interpolation, active=active
    )  # (C, N + 3, N + 3)
    centred, raw, n = centred_sums(gram)
    N = motion.n_params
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


class AbstractForwardAdditive(AbstractMethod):
    """A forward-additive step (Table I, S1-S4): ``p <- p + dp``, every sum of the step
    from one Gram pass (:func:`forward_correlation`); subclasses give the perturbation
    rule ``dp`` of the linearised criterion."""

    image_gradients: ClassVar[bool] = True
    template_gradients: ClassVar[bool] = False
    gram_step: ClassVar[bool] = True

    @abc.abstractmethod
    def perturbation(
        self, a_dot_b, b_norm2, G_a: Float[Array, " N"], G_b: Float[Array, " N"], hessian
    ) -> tuple[Float[Array, " N"], Bool[Array, ""]]:
        """``(dp, defined)`` from the projections (see :func:`ecc_perturbation`)."""

    def init(self, problem: Problem, config: Config, params0) -> tuple[ForwardData, None]:
        return forward_data(problem, config, params0), None

    def step(self, problem, data: ForwardData, config: Config, p, carry, active) -> StepOutput:
        # A stopped pair's pixels are skipped in the Gram pass: its sums are not needed.
        sums = forward_correlation(problem, data, config, p, active)
        dp, rho, status = closed_form_update(sums, self.perturbation)
        return StepOutput(config.motion.additive_update(p, dp), rho, jnp.linalg.norm(dp), status)


# ----------------------------------------------------------------------------- FA-ECC
class FaEcc(AbstractForwardAdditive):
    """FA-ECC (Table I): ``p <- p + dp`` with dp of eqs. (16)-(18)."""

    perturbation = staticmethod(ecc_perturbation)


# ----------------------------------------------------------------------------- IC-ECC
class IcData(NamedTuple):
    """IC-ECC's precomputation: the template Jacobian and its Hessian (Sec. III-C).

    Attributes:
        jacobian: (K, C, N) template gradients times d phi / dp at the identity,
            zero-mean over the template's valid pixels.
        hessian: (N, N) ``jacobian^T jacobian`` over the template's valid pixels.
    """

    jacobian: Float[Array, "K C N"]
    hessian: Float[Array, "N N"]


def current_hessian(data: IcData, template_valid, valid) -> Float[Array, "N N"]:
    """The precomputed Hessian restricted to the pixels valid now, zero-mean over them.

    Exact: removes the rows that left the valid set (skipped by ``lax.cond`` when none
    did, so an unbatched IC iteration stays O(KN) while the template is inside the
    image) and re-centres the columns on the remaining pixels.
    """
    G = data.jacobian
    lost = template_valid & ~valid
    raw = data.hessian - jax.lax.cond(
        jnp.any(lost),
        lambda: jnp.einsum("kcn,kcm,k->nm", G, G, lost.astype(G.dtype)),
        lambda: jnp.zeros_like(data.hessian),
    )
    n = jnp.maximum(valid.sum(), 1)
    mean = jnp.einsum("kcn,k->cn", G, valid.astype(G.dtype)) / n
    return raw - n * jnp.einsum("cn,cm->nm", mean, mean)


class IcEcc(AbstractMethod):
    """IC-ECC (Sec. III-C): the FA-ECC step with the images' roles swapped, ``a`` the warped
    image, ``b`` the template, ``G`` the template's Jacobian at the identity (computed
    once, with its Hessian); ``W(p) <- W(p) o W(dp)^-1``."""

    image_gradients: ClassVar[bool] = False
    template_gradients: ClassVar[bool] = True
    gram_step: ClassVar[bool] = False

    def init(self, problem: Problem, config: Config, params0) -> tuple[IcData, None]:
        G = centre(template_jacobian(problem, config.motion), problem.template_valid)
        return IcData(G, jnp.einsum("kcn,kcm->nm", G, G)), None

    def step(self, problem, data: IcData, config: Config, p, carry, active) -> StepOutput:
        s = sample_centred(problem, config, p)
        hessian = current_hessian(data, problem.template_valid, s.valid)
        dp, rho, status = closed_form_update(
            Correlation.of_vectors(s.i_bar, s.t_bar, data.jacobian, hessian, s), ecc_perturbation
        )
        new_p = config.motion.inverse_compositional_update(p, jnp.where(status == RUNNING, dp, 0))
        return StepOutput(new_p, rho, jnp.linalg.norm(dp), status)
