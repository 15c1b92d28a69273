"""What an alignment method is, and the pieces every method's step shares.

A method is a :class:`Method`: a pair of pure functions the driver in ``align.py``
calls on one pyramid level,

* ``prepare(problem, config, params0) -> (data, carry)``: what stays constant over the
  iterations (``data``, e.g. a template Jacobian) and the initial value of any state a
  method carries from one iteration to the next besides the warp (``carry``, e.g.
  appearance parameters or a solver's state; None for most methods);
* ``step(problem, data, config, params, carry) -> StepOutput``: one iteration;
* optionally ``fixed_point(problem, config, params) -> params``: a map of the warp
  parameters alone whose fixed point is the method's solution, for implicit
  differentiation (``adjoint="implicit"``). By default it is one ``step`` from a fresh
  ``prepare``; a method whose carried state is part of its solution (SIC's appearance)
  or whose step depends on solver state (optimistix) supplies its own.

The driver owns the loop, termination and status bookkeeping; a step only reports.
A new method is one module with these two functions, registered in
``align.METHODS``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax.numpy as jnp
from jax.scipy.linalg import cho_solve
from jaxtyping import Array, Bool, Float, Int

from .objective import Problem, centre
from .results import RUNNING, Status
from .warps import Motion

__all__ = ["Config", "Correlation", "Method", "SpdSolver", "StepOutput"]


@dataclass(frozen=True)
class Config:
    """The static part of an alignment (one compiled core per distinct value)."""

    motion: Motion
    method: str
    max_iters: tuple[int, ...]  # per pyramid level, coarse first
    blur_sigma: tuple[float, ...]  # per pyramid level, coarse first
    interpolation: str
    history: bool
    adjoint: str
    solver: Any = None  # an optimistix solver, for method="optimistix"
    search: bool = False  # init="search": seed with a global translation search

    @property
    def levels(self) -> int:
        return len(self.max_iters)


class StepOutput(NamedTuple):
    """One iteration's outcome.

    Attributes:
        params: (N,) the updated parameters (used when ``status`` is RUNNING or CONVERGED).
        rho: correlation at the parameters the step started from.
        dp_norm: Euclidean norm of the parameter update (the paper's stopping quantity;
            ``inf`` for an iteration that did not move the warp by design, e.g. a
            rejected trust-region step).
        status: ``RUNNING`` (-1) when the update is usable, ``CONVERGED`` when the
            method's own criterion says it is the last one, else a :class:`Status` code.
        carry: the method's state for the next iteration (None for most methods).
    """

    params: Float[Array, " N"]
    rho: Float[Array, ""]
    dp_norm: Float[Array, ""]
    status: Int[Array, ""]
    carry: Any = None


class Method(NamedTuple):
    """An iterative alignment method: its precomputation, its step and what it samples."""

    prepare: Callable[[Problem, Config, Float[Array, " N"]], tuple[Any, Any]]
    step: Callable[..., StepOutput]
    image_gradients: bool  # does the step sample the image's gradients?
    template_gradients: bool  # does prepare need the template's gradients?
    fixed_point: Callable[[Problem, Config, Float[Array, " N"]], Float[Array, " N"]] | None = None
    gram_pass: bool = False  # is the step one ecc_jax.gram.forward_gram pass (CPU kernel)?

    def fixed_point_map(self, problem: Problem, config: Config, p: Float[Array, " N"]):
        """``fixed_point``, or by default one ``step`` from a fresh ``prepare``."""
        if self.fixed_point is not None:
            return self.fixed_point(problem, config, p)
        data, carry = self.prepare(problem, config, p)
        return self.step(problem, data, config, p, carry).params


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
        ok = positive & jnp.all(jnp.isfinite(L)) & (jnp.min(pivots) > 10 * n * eps(H))
        return cls(jnp.where(ok, L, jnp.eye(n, dtype=H.dtype)), d, ok)

    def solve(self, b: Float[Array, " N"]) -> Float[Array, " N"]:
        return cho_solve((self.factor, True), b / self.scale) / self.scale


def eps(x: Array) -> float:
    """Machine epsilon of ``x``'s dtype."""
    return float(jnp.finfo(x.dtype).eps)


# ----------------------------------------------------------------------------- shared checks
def is_flat(x_bar: Float[Array, "K C"], x: Float[Array, "K C"], valid) -> Bool[Array, ""]:
    """True when a centred signal has no variance above rounding level."""
    n = jnp.maximum(valid.sum(), 1)
    peak = jnp.max(jnp.where(valid[:, None], jnp.abs(x), 0))
    return jnp.sum(x_bar * x_bar) <= n * (100 * eps(x) * peak) ** 2


def finite_where(valid: Bool[Array, " K"], *arrays: Float[Array, "K ..."]) -> Bool[Array, ""]:
    """True when every array is finite on the valid rows."""
    finite = [jnp.isfinite(a).reshape(a.shape[0], -1).all(axis=1) for a in arrays]
    return jnp.all(~valid | jnp.stack(finite).all(axis=0))


def step_status(
    n_params: int,
    n_valid: Int[Array, ""],
    finite: Bool[Array, ""],
    degenerate: Bool[Array, ""],
    dp: Float[Array, " N"],
) -> Int[Array, ""]:
    """Status of a step, in order of precedence: overlap, finiteness, degeneracy, the update."""
    return jnp.select(
        [n_valid < n_params + 2, ~finite, degenerate, ~jnp.all(jnp.isfinite(dp))],
        [Status.NO_OVERLAP, Status.NONFINITE, Status.DEGENERATE, Status.NONFINITE],
        RUNNING,
    ).astype(jnp.int32)


def unit(x_bar: Float[Array, "K C"]) -> Float[Array, "K C"]:
    """``x_bar / ||x_bar||`` (zero stays zero)."""
    norm = jnp.sqrt(jnp.sum(x_bar * x_bar))
    return x_bar / jnp.where(norm > 0, norm, 1)


# ----------------------------------------------------------------------------- shared pieces
def template_jacobian(problem: Problem, motion: Motion) -> Float[Array, "K C N"]:
    """The template's gradients times d phi / dp at the identity (inverse methods), (K, C, N)."""
    identity = motion.identity_params(problem.template.dtype)
    gx, gy = problem.template_gradients[..., 0].T, problem.template_gradients[..., 1].T
    return jnp.moveaxis(motion.steepest_descent(identity, problem.grid, gx, gy), -1, 0)


class Correlation(NamedTuple):
    """The sums that define the linearised correlation ``a^T (b + G dp) / ||b + G dp||``.

    ``a`` and ``b`` are zero-mean and ``G`` column-zero-mean over the valid pixels;
    every sum runs over them and the channels. A closed-form step needs nothing else.

    Attributes:
        hessian: (N, N) ``G^T G``.
        G_a, G_b: (N,) ``G^T a`` and ``G^T b``.
        a_dot_b, a_norm2, b_norm2: ``a^T b``, ``||a||^2``, ``||b||^2``.
        n_valid: the number of valid pixels.
        finite: everything above is finite.
        flat: ``a`` or ``b`` has no variance above rounding level.
    """

    hessian: Float[Array, "N N"]
    G_a: Float[Array, " N"]
    G_b: Float[Array, " N"]
    a_dot_b: Float[Array, ""]
    a_norm2: Float[Array, ""]
    b_norm2: Float[Array, ""]
    n_valid: Array
    finite: Bool[Array, ""]
    flat: Bool[Array, ""]

    @classmethod
    def of_vectors(cls, a_bar, b_bar, G, hessian, sampled: Sampled) -> Correlation:
        """The sums from centred ``a``, ``b`` (K, C), ``G`` (K, C, N) and ``G^T G``."""
        return cls(
            hessian,
            jnp.einsum("kcn,kc->n", G, a_bar),
            jnp.einsum("kcn,kc->n", G, b_bar),
            jnp.sum(a_bar * b_bar),
            jnp.sum(a_bar * a_bar),
            jnp.sum(b_bar * b_bar),
            sampled.valid.sum(),
            sampled.finite,
            sampled.flat,
        )


class Sampled(NamedTuple):
    """The image sampled at the current warp, with the centred vectors every method needs."""

    values: Float[Array, "K D"]  # every sampled channel (the image, then any gradients)
    valid: Bool[Array, " K"]
    t_bar: Float[Array, "K C"]  # zero-mean template over ``valid``
    i_bar: Float[Array, "K C"]  # zero-mean warped image over ``valid``
    finite: Bool[Array, ""]  # template and samples finite on ``valid``
    flat: Bool[Array, ""]  # template or warped image without variance

    @property
    def warped(self) -> Float[Array, "K C"]:
        return self.values[:, : self.t_bar.shape[1]]

    @property
    def rho(self) -> Float[Array, ""]:
        """The correlation at the sampled warp (0 where a side is flat)."""
        return jnp.sum(unit(self.t_bar) * unit(self.i_bar))


def sample_centred(problem: Problem, config: Config, p: Float[Array, " N"]) -> Sampled:
    """Step S1 of Table I: warp the image, centre both vectors over the valid pixels."""
    values, valid = problem.sample(config.motion.matrix(p), config.interpolation)
    warped = values[:, : problem.n_channels]
    t_bar, i_bar = centre(problem.template, valid), centre(warped, valid)
    flat = is_flat(t_bar, problem.template, valid) | is_flat(i_bar, warped, valid)
    finite = finite_where(valid, problem.template, values)
    return Sampled(values, valid, t_bar, i_bar, finite, flat)
