"""The Lucas-Kanade family the paper compares against: FA-LK (eq. 26) and SIC.

Both minimise an SSD with a gain and a bias instead of maximising rho.

FA-LK (Sec. III-D): the criterion of eq. (25), ``||i_w(p)_bar||^2 (1 - rho^2(p))``,
linearised in ``dp`` like FA-ECC, is minimised by eq. (26),

    dp = H^-1 G^T (lambda_LK i_r_hat - i_w_bar),
    lambda_LK = (i_r_hat^T i_w_bar - i_r_hat^T P_G i_w_bar) / (1 - i_r_hat^T P_G i_r_hat),

FA-ECC's update with another scalar in front of ``i_r_hat``; ``p <- p + dp``.

SIC: the Simultaneous Inverse Compositional algorithm (Baker, Gross & Matthews,
"Lucas-Kanade 20 Years On: Part 3", CMU-RI-TR-03-35, 2003) with the linear
appearance model {template, constant}: it minimises

    sum_x [ (1 + g) T(W(x; dp)) + b_c - I(W(x; p)) ]^2

over the warp increment ``dp`` and the appearance increments jointly, by Gauss-Newton
on the (N + 1 + C)-column steepest-descent images ``[(1 + g) grad T dW/dp, T, 1_c]``
(a gain ``g`` shared by the channels, a bias ``b_c`` per channel, the photometric
model of rho), then ``W(p) <- W(p) o W(dp)^-1`` and ``(g, b) <- (g, b) + (dg, db)``.
The Hessian depends on ``g``, so it is rebuilt every iteration: O(K (N + 1 + C)^2),
against IC-ECC's O(K N).
"""

from __future__ import annotations

from typing import ClassVar

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ..objective import Problem, eps, masked_mean
from ..results import RUNNING
from .base import (
    AbstractMethod,
    Config,
    SpdSolver,
    StepOutput,
    sample_centred,
    step_status,
    template_jacobian,
)
from .ecc import AbstractForwardAdditive, projections

__all__ = ["FaLk", "Sic", "lk_perturbation"]


# ----------------------------------------------------------------------------- FA-LK
def lk_perturbation(
    a_dot_b: Float[Array, ""],
    b_norm2: Float[Array, ""],
    G_a: Float[Array, " N"],
    G_b: Float[Array, " N"],
    hessian: SpdSolver,
) -> tuple[Float[Array, " N"], Bool[Array, ""]]:
    """Eq. (26): ``dp`` (N,), and whether it is defined (``1 - a^T P_G a > 0``).

    Same arguments as :func:`ecc_jax.methods.ecc.ecc_perturbation`: ``a`` the unit zero-mean
    template, ``b`` the zero-mean warped image, ``hessian`` the factored ``G^T G``.
    """
    Hinv_a, Hinv_b, aPa, aPb, _ = projections(G_a, G_b, hessian)
    residual = 1 - aPa  # the part of the template outside the span of G
    defined = residual > 100 * eps(residual)
    lam = (a_dot_b - aPb) / jnp.where(defined, residual, 1)
    return lam * Hinv_a - Hinv_b, defined


class FaLk(AbstractForwardAdditive):
    """FA-LK: ``p <- p + dp`` with dp of eq. (26)."""

    perturbation = staticmethod(lk_perturbation)


# ----------------------------------------------------------------------------- SIC
class Sic(AbstractMethod):
    """SIC: a joint Gauss-Newton step in the warp and the appearance (the module docstring).

    ``data`` is the template Jacobian at the identity (K, C, N); ``carry`` the
    appearance ``(g, b_1..b_C)``, zero at the start.
    """

    image_gradients: ClassVar[bool] = False
    template_gradients: ClassVar[bool] = True
    gram_step: ClassVar[bool] = False

    def init(self, problem: Problem, config: Config, params0):
        appearance = jnp.zeros(1 + problem.n_channels, problem.template.dtype)
        return template_jacobian(problem, config.motion), appearance

    def step(self, problem, jacobian, config: Config, p, appearance, active) -> StepOutput:
        s = sample_centred(problem, config, p)
        K, C, N = jacobian.shape
        gain, bias = 1 + appearance[0], appearance[1:]
        template = problem.template
        error = jnp.where(s.valid[:, None], gain * template + bias - s.warped, 0)
        steepest = jnp.concatenate(
            [gain * jacobian, template[..., None], jnp.broadcast_to(jnp.eye(C), (K, C, C))],
            axis=-1,
        )
        steepest = jnp.where(s.valid[:, None, None], steepest, 0)
        hessian = SpdSolver.of(jnp.einsum("kca,kcb->ab", steepest, steepest))
        delta = -hessian.solve(jnp.einsum("kca,kc->a", steepest, error))
        dp = delta[:N]
        status = step_status(N, s.valid.sum(), s.finite, s.flat | ~hessian.ok, delta)
        new_p = config.motion.inverse_compositional_update(p, jnp.where(status == RUNNING, dp, 0))
        return StepOutput(new_p, s.rho, jnp.linalg.norm(dp), status, appearance + delta[N:])

    def fixed_point(self, problem: Problem, config: Config, p: Float[Array, " N"]):
        """A SIC step from the appearance that fits best at ``p``: at SIC's solution the
        appearance increments vanish, so the appearance is the least-squares fit of the
        warped image by ``(1 + g) T + b_c``."""
        s = sample_centred(problem, config, p)
        template = problem.template
        gain = jnp.sum(s.t_bar * s.i_bar) / jnp.sum(s.t_bar * s.t_bar) - 1
        bias = masked_mean(s.warped, s.valid) - (1 + gain) * masked_mean(template, s.valid)
        appearance = jnp.concatenate([gain[None], bias])
        jacobian = template_jacobian(problem, config.motion)
        return self.step(problem, jacobian, config, p, appearance, jnp.asarray(True)).params
