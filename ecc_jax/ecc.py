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

A method is a pair ``(prepare, step)``: ``prepare(problem, motion)`` precomputes
what is constant over the iterations; ``step(problem, data, motion, interpolation, p)``
returns one :class:`StepOutput`. The loop that iterates them lives in ``align.py``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.linalg import cho_solve
from jaxtyping import Array, Bool, Float, Int

from .objective import Problem, centre
from .results import RUNNING, Status
from .warps import Motion

__all__ = ["METHODS", "Method", "StepOutput", "ecc_perturbation"]


class StepOutput(NamedTuple):
    """One iteration's outcome.

    Attributes:
        params: (N,) the updated parameters (meaningless unless ``status == RUNNING``).
        rho: correlation at the parameters the step started from.
        dp_norm: Euclidean norm of the parameter update (the paper's stopping quantity).
        status: ``RUNNING`` (-1) when the update is usable, else a :class:`Status` code.
    """

    params: Float[Array, " N"]
    rho: Float[Array, ""]
    dp_norm: Float[Array, ""]
    status: Int[Array, ""]


class Method(NamedTuple):
    """An iterative alignment method: its precomputation, its step and what it samples."""

    prepare: Callable[[Problem, Motion], Any]
    step: Callable[..., StepOutput]
    image_gradients: bool  # does the step sample the image's gradients?
    template_gradients: bool  # does prepare need the template's gradients?


# ----------------------------------------------------------------------------- linear algebra
class SpdSolver(NamedTuple):
    """Cholesky factor of a Jacobi-scaled symmetric positive definite N x N matrix."""

    factor: Float[Array, "N N"]
    scale: Float[Array, " N"]
    ok: Bool[Array, ""]

    @classmethod
    def of(cls, H: Float[Array, "N N"]) -> SpdSolver:
        """Factor ``H``; ``ok`` is False when H is singular to working precision."""
        n = H.shape[0]
        d = jnp.sqrt(jnp.diagonal(H))
        positive = jnp.all(d > 0)
        d = jnp.where(positive, d, 1)
        L = jnp.linalg.cholesky(H / jnp.outer(d, d))
        pivots = jnp.diagonal(L) ** 2
        ok = positive & jnp.all(jnp.isfinite(L)) & (jnp.min(pivots) > 10 * n * _eps(H))
        return cls(jnp.where(ok, L, jnp.eye(n, dtype=H.dtype)), d, ok)

    def solve(self, b: Float[Array, " N"]) -> Float[Array, " N"]:
        return cho_solve((self.factor, True), b / self.scale) / self.scale


def _eps(x: Array) -> float:
    return float(jnp.finfo(x.dtype).eps)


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
    Hinv_a, Hinv_b = hessian.solve(G_a), hessian.solve(G_b)
    aPa, aPb, bPb = G_a @ Hinv_a, G_a @ Hinv_b, G_b @ Hinv_b
    maximum_exists = a_dot_b > aPb  # Theorem I, first case
    lam_max = (b_norm2 - bPb) / jnp.where(maximum_exists, a_dot_b - aPb, 1)
    safe_aPa = jnp.where(aPa > 0, aPa, 1)
    lam_1 = jnp.sqrt(jnp.maximum(bPb, 0) / safe_aPa)
    lam_2 = (aPb - a_dot_b) / safe_aPa
    lam = jnp.where(maximum_exists, lam_max, jnp.maximum(lam_1, lam_2))
    return lam * Hinv_a - Hinv_b, maximum_exists | (aPa > 0)


# ----------------------------------------------------------------------------- shared checks
def _flat(x_bar: Float[Array, "K C"], x: Float[Array, "K C"], valid) -> Bool[Array, ""]:
    """True when a centred signal has no variance above rounding level."""
    n = jnp.maximum(valid.sum(), 1)
    peak = jnp.max(jnp.where(valid[:, None], jnp.abs(x), 0))
    return jnp.sum(x_bar * x_bar) <= n * (100 * _eps(x) * peak) ** 2


def _finite_where(valid: Bool[Array, " K"], *arrays: Float[Array, "K ..."]) -> Bool[Array, ""]:
    """True when every array is finite on the valid rows."""
    finite = [jnp.isfinite(a).reshape(a.shape[0], -1).all(axis=1) for a in arrays]
    return jnp.all(~valid | jnp.stack(finite).all(axis=0))


def step_status(
    n_params: int,
    valid: Bool[Array, " K"],
    finite: Bool[Array, ""],
    degenerate: Bool[Array, ""],
    dp: Float[Array, " N"],
) -> Int[Array, ""]:
    """Status of a step, in order of precedence: overlap, finiteness, degeneracy, the update."""
    no_overlap = valid.sum() < n_params + 2
    return jnp.select(
        [no_overlap, ~finite, degenerate, ~jnp.all(jnp.isfinite(dp))],
        [Status.NO_OVERLAP, Status.NONFINITE, Status.DEGENERATE, Status.NONFINITE],
        RUNNING,
    ).astype(jnp.int32)


def _unit(x_bar):
    norm = jnp.sqrt(jnp.sum(x_bar * x_bar))
    return x_bar / jnp.where(norm > 0, norm, 1)


# ----------------------------------------------------------------------------- one step, shared
def warped_jacobian(
    gradients: Float[Array, "K C 2"],
    motion: Motion,
    p: Float[Array, " N"],
    grid: Float[Array, "K 2"],
) -> Float[Array, "K C N"]:
    """G of eq. (7): image gradients at the warped points times d phi / dp, (K, C, N)."""
    J = motion.jacobian(p, grid)
    # Broadcast, not einsum: a K-batched 2x2-by-2xN product is slow as an XLA dot on CPU.
    return gradients[..., 0:1] * J[:, None, 0, :] + gradients[..., 1:2] * J[:, None, 1, :]


class Sampled(NamedTuple):
    """The image sampled at the current warp, with the centred vectors both methods need."""

    values: Float[Array, "K D"]  # every sampled channel (image, then gradients if packed)
    valid: Bool[Array, " K"]
    t_bar: Float[Array, "K C"]  # zero-mean template over ``valid``
    i_bar: Float[Array, "K C"]  # zero-mean warped image over ``valid``
    finite: Bool[Array, ""]  # template and samples finite on ``valid``
    flat: Bool[Array, ""]  # template or warped image without variance


def sample_centred(problem: Problem, motion: Motion, interpolation: str, p) -> Sampled:
    """Step S1 of Table I: warp the image, centre both vectors over the valid pixels."""
    values, valid = problem.sample(motion.matrix(p), interpolation)
    warped = values[:, : problem.n_channels]
    t_bar, i_bar = centre(problem.template, valid), centre(warped, valid)
    flat = _flat(t_bar, problem.template, valid) | _flat(i_bar, warped, valid)
    finite = _finite_where(valid, problem.template, values)
    return Sampled(values, valid, t_bar, i_bar, finite, flat)


def _ecc_update(
    a_bar: Float[Array, "K C"],
    b_bar: Float[Array, "K C"],
    G: Float[Array, "K C N"],
    hessian: SpdSolver,
    sampled: Sampled,
) -> tuple[Float[Array, " N"], Float[Array, ""], Int[Array, ""]]:
    """The perturbation maximising corr(a, b + G dp) for centred a, b: (dp, rho, status)."""
    a_hat = _unit(a_bar)
    b_norm2 = jnp.sum(b_bar * b_bar)
    a_dot_b = jnp.sum(a_hat * b_bar)
    G_a, G_b = jnp.einsum("kcn,kc->n", G, a_hat), jnp.einsum("kcn,kc->n", G, b_bar)
    dp, defined = ecc_perturbation(a_dot_b, b_norm2, G_a, G_b, hessian)
    rho = a_dot_b / jnp.sqrt(jnp.where(b_norm2 > 0, b_norm2, 1))
    degenerate = sampled.flat | ~hessian.ok | ~defined
    return dp, rho, step_status(G.shape[-1], sampled.valid, sampled.finite, degenerate, dp)


# ----------------------------------------------------------------------------- FA-ECC
def _no_precomputation(problem: Problem, motion: Motion) -> None:
    return None


def fa_ecc_step(
    problem: Problem, data: None, motion: Motion, interpolation: str, p: Float[Array, " N"]
) -> StepOutput:
    """One FA-ECC iteration (Table I, steps S1-S4)."""
    C = problem.n_channels
    s = sample_centred(problem, motion, interpolation, p)
    gradients = jnp.stack([s.values[:, C : 2 * C], s.values[:, 2 * C :]], axis=-1)
    G = centre(warped_jacobian(gradients, motion, p, problem.grid), s.valid)
    hessian = SpdSolver.of(jnp.einsum("kcn,kcm->nm", G, G))
    dp, rho, status = _ecc_update(s.t_bar, s.i_bar, G, hessian, s)
    return StepOutput(motion.additive_update(p, dp), rho, jnp.linalg.norm(dp), status)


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


def ic_ecc_prepare(problem: Problem, motion: Motion) -> IcData:
    identity = motion.identity_params(problem.template.dtype)
    G = warped_jacobian(problem.template_gradients, motion, identity, problem.grid)
    G = centre(G, problem.template_valid)
    return IcData(G, jnp.einsum("kcn,kcm->nm", G, G))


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


def ic_ecc_step(
    problem: Problem, data: IcData, motion: Motion, interpolation: str, p: Float[Array, " N"]
) -> StepOutput:
    """One IC-ECC iteration: the FA-ECC step with the images' roles swapped."""
    s = sample_centred(problem, motion, interpolation, p)
    hessian = SpdSolver.of(current_hessian(data, problem.template_valid, s.valid))
    dp, rho, status = _ecc_update(s.i_bar, s.t_bar, data.jacobian, hessian, s)
    new_p = motion.inverse_compositional_update(p, jnp.where(status == RUNNING, dp, 0))
    return StepOutput(new_p, rho, jnp.linalg.norm(dp), status)


METHODS: dict[str, Method] = {
    "fa-ecc": Method(
        _no_precomputation, fa_ecc_step, image_gradients=True, template_gradients=False
    ),
    "ic-ecc": Method(ic_ecc_prepare, ic_ecc_step, image_gradients=False, template_gradients=True),
}
