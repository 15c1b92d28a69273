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
The biases are eliminated exactly (for fixed ``dp, dg`` the best ``db_c`` centres the
residual of channel ``c``), which leaves the normal equations of the centred columns
``[(1 + g) G, T]``: every sum is an entry of IC-ECC's Gram matrix of
``[G, T, I(W(p)), 1]``, which does not depend on ``g``, so a SIC step costs one IC-ECC
pass.
"""

from __future__ import annotations

from typing import ClassVar

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ..objective import Problem, correlation_of_sums, eps
from ..results import RUNNING
from .base import AbstractMethod, Config, SpdSolver, StepOutput, step_status, template_jacobian
from .ecc import (
    AbstractForwardAdditive,
    GramData,
    gram_correlation,
    gram_data,
    projections,
    step_gram,
)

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

    ``data`` is IC-ECC's :class:`~ecc_jax.methods.ecc.GramData`; ``carry`` the
    appearance ``(g, b_1..b_C)``, zero at the start.
    """

    image_gradients: ClassVar[bool] = False
    template_gradients: ClassVar[bool] = True
    gram_step: ClassVar[bool] = True

    def init(self, problem: Problem, config: Config, params0):
        appearance = jnp.zeros(1 + problem.n_channels, problem.template.dtype)
        jacobian = template_jacobian(problem, config.motion)
        return gram_data(problem, jacobian), appearance

    def step(self, problem, data: GramData, config: Config, p, appearance, active) -> StepOutput:
        gram = step_gram(problem, data, config, p, self.image_gradients, active)
        return _sic_update(gram, data, config, p, appearance)

    def fixed_point(self, problem: Problem, config: Config, p: Float[Array, " N"]):
        """A SIC step from the appearance that fits best at ``p``: at SIC's solution the
        appearance increments vanish, so the appearance is the least-squares fit of the
        warped image by ``(1 + g) T + b_c``."""
        data, _ = self.init(problem, config, p)
        gram = step_gram(problem, data, config, p, self.image_gradients)
        N = config.motion.n_params
        sums = gram_correlation(gram, data, N)
        gain = sums.a_dot_b / sums.a_norm2 - 1
        means = _channel_means(gram, data, N)
        appearance = jnp.concatenate([gain[None], means[:, N + 1] - (1 + gain) * means[:, N]])
        return _sic_update(gram, data, config, p, appearance).params


def _channel_means(gram, data: GramData, N: int) -> Float[Array, "C M"]:
    """Per channel, the valid pixels' means of the columns ``[G, t, i]`` (``t`` and ``i``
    in image units, their offsets added back)."""
    means = gram[:, -1, :-1] / jnp.maximum(gram[0, -1, -1], 1)
    return means.at[:, N].add(data.template_offset).at[:, N + 1].add(data.image_offset)


def _sic_update(gram, data: GramData, config: Config, p, appearance) -> StepOutput:
    """The SIC step of the module docstring from IC-ECC's Gram matrices at ``W(p)``."""
    N = config.motion.n_params
    sums = gram_correlation(gram, data, N)  # centred: a = template, b = warped image
    gain = 1 + appearance[0]
    # Centred columns S = [gain G, t] and residual e = gain t - i (the biases drop out).
    scale = jnp.concatenate([jnp.full(N, gain), jnp.ones(1, gain.dtype)])
    S_S = jnp.block([[sums.hessian, sums.G_a[:, None]], [sums.G_a[None], sums.a_norm2[None, None]]])
    S_t = jnp.concatenate([sums.G_a, sums.a_norm2[None]])
    S_i = jnp.concatenate([sums.G_b, sums.a_dot_b[None]])
    hessian = SpdSolver.of(S_S * jnp.outer(scale, scale))
    step = -hessian.solve(scale * (gain * S_t - S_i))  # (dp, dg)
    means = _channel_means(gram, data, N)  # the best bias increments for (dp, dg)
    residual_means = gain * means[:, N] + appearance[1:] - means[:, N + 1]
    d_bias = -residual_means - means[:, : N + 1] @ (scale * step)
    delta = jnp.concatenate([step, d_bias])
    dp = delta[:N]
    degenerate = sums.flat | ~hessian.ok
    status = step_status(N, sums.n_valid, sums.finite, degenerate, delta)
    new_p = config.motion.inverse_compositional_update(p, jnp.where(status == RUNNING, dp, 0))
    rho = correlation_of_sums(sums.a_dot_b, sums.a_norm2, sums.b_norm2)
    return StepOutput(new_p, rho, jnp.linalg.norm(dp), status, appearance + delta[N:])
