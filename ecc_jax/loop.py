"""The iteration loop of one pyramid level: state, the stopping rule, statuses.

:func:`iterate` runs a method's step from a start warp until the step reports trouble,
the update falls below ``tol`` (or rho changes by less than ``rho_tol``), the iterate
cycles within a few hundred ``tol`` (see ``CYCLE``), or ``max_iters`` steps have been
applied. It knows nothing about the method but its contract
(:class:`~ecc_jax.methods.AbstractMethod`); the step knows nothing about termination.
Under ``vmap`` a stopped pair keeps stepping with the others: the loop freezes its state
with ``where`` and tells the step so (``active``).

A pair whose step falls below ``tol`` (or closes a cycle) returns the warp that step
started from, the step not applied: the step's own pass measured rho there (and the forward
sums), so only the other pairs (``MAX_ITERS``, ``rho_tol``, a method's own stop, trouble)
take one more pass for the rho of the returned warp.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .gram import correlation_at
from .methods import AbstractForwardAdditive, AbstractMethod, Config, StepOutput
from .methods.base import Correlation
from .methods.ecc import GramData, forward_sums
from .objective import Problem, correlation_of_sums
from .results import RUNNING, Alignment, Status, select

__all__ = [
    "CYCLE",
    "CYCLE_SPAN",
    "MAX_AREA_CHANGE",
    "MAX_STRETCH",
    "Budget",
    "Footprint",
    "footprint",
    "footprint_checks",
    "iterate",
    "ran_away",
    "rho_at",
]


# Where rho kinks at the scale of the steps (bilinear sampling's derivative jumps where the
# warped grid crosses pixel boundaries), Gauss-Newton steps about the kink can repeat for
# good instead of shrinking: the iterate comes back to where it was 2, 3 or 4 updates
# before. A level stops CONVERGED where it comes back within tol of one of its last
# CYCLE iterates and each of its last CYCLE steps is below CYCLE_SPAN * tol. Steps that
# keep one direction meet that only once the last is below tol; a wandering iteration's
# steps are far above CYCLE_SPAN * tol.
CYCLE = 4  # updates: cycles of period 2, 3 and 4
CYCLE_SPAN = 100.0  # a cycle's steps at most this many tol


class Budget(NamedTuple):
    """When a level stops: ``max_iters`` (static), ``tol`` and ``rho_tol`` (traced; a
    negative ``rho_tol`` is off)."""

    max_iters: int
    tol: Float[Array, ""]
    rho_tol: Float[Array, ""]


class LoopState(NamedTuple):
    """What the loop carries from one iteration to the next."""

    params: Float[Array, " N"]
    carry: Any  # the method's own state (None for most methods)
    iterations: Int[Array, ""]
    status: Int[Array, ""]
    rho: Float[Array, ""]  # rho at the parameters before the last update (for rho_tol)
    start_rho: Float[Array, ""]  # rho at the level's start, from the first step (NaN before)
    recent: Float[Array, "CYCLE N"]  # the last CYCLE iterates, oldest first (NaN before)
    recent_steps: Float[Array, " CYCLE"]  # the last CYCLE steps' dp_norm (inf before)
    measured: Bool[Array, ""]  # stopped where its last step started: rho (and sums) known
    sums: Correlation | None  # the forward sums there, where the level returns them
    warps: Float[Array, "J 3 3"] | None
    rhos: Float[Array, " J"] | None


def iterate(
    problem: Problem,
    method: AbstractMethod,
    config: Config,
    params0: Float[Array, " N"],
    finite_init: Bool[Array, ""],
    budget: Budget,
    history: bool,
    final_sums: bool = False,
) -> tuple[Alignment, Float[Array, ""], Correlation | None]:
    """Iterate ``method``'s step from ``params0`` on one level.

    ``finite_init`` False starts the level as NONFINITE (no step is applied). With
    ``config.adjoint == "unrolled"`` the loop is a fixed-length ``lax.scan`` (it can be
    differentiated), else a ``lax.while_loop``. With ``final_sums``, a forward-additive
    Gram method's final rho comes from a pass with the Jacobian, whose sums are returned
    (a later stage's test needs them there: :func:`ecc_jax.prefilter.agreement`).

    Returns:
        The level's result, rho at ``params0`` (NaN if no step ran), and the forward
        step's sums at the returned warp (None unless ``final_sums`` gave them).
    """
    data, carry0 = method.init(problem, config, params0)

    def step(state: LoopState, active) -> StepOutput:
        return method.step(problem, data, config, state.params, state.carry, active)

    def body(state: LoopState) -> LoopState:
        active = state.status == RUNNING
        return _advance(state, step(state, active), active, budget, config, history)

    state = _initial_state(params0, carry0, finite_init, config, budget.max_iters, history)
    final_sums = final_sums and isinstance(method, AbstractForwardAdditive)
    if final_sums:  # carried from the step that stops the level (zeros before)
        shapes = jax.eval_shape(step, state, True).sums
        state = state._replace(sums=jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes))
    if config.adjoint == "unrolled":
        state, _ = jax.lax.scan(lambda s, _: (body(s), None), state, length=budget.max_iters)
    else:
        state = jax.lax.while_loop(
            lambda s: (s.status == RUNNING) & (s.iterations < budget.max_iters), body, state
        )
    rho, n_valid, sums = _final_pass(problem, config, state, data, finite_init, final_sums)
    result = _finish(problem, config, state, params0, history, rho, n_valid)
    return result, state.start_rho, sums


def _final_pass(problem: Problem, config: Config, state: LoopState, data, finite_init, sums: bool):
    """rho and the valid pixels' count at the returned parameters (and with ``sums`` the
    forward sums there), from one more pass for the pairs that need it: a pair stopped by
    the loop's rule kept the parameters its last step started from, whose rho (and sums)
    that step measured; the kernel skips the others' pixels."""
    needs = finite_init & ~state.measured
    if sums:
        passed = forward_sums(problem, config, state.params, data, needs)
        found = select(state.measured, state.sums, passed)
        rho = correlation_of_sums(found.a_dot_b, found.a_norm2, found.b_norm2)
        return rho, jnp.round(found.n_valid).astype(jnp.int32), found
    # The Gram steps' offset, near the image's mean: rho in one pass.
    offset = data.image_offset if isinstance(data, GramData) else None
    rho, n_valid = rho_at(problem.counting(needs), config, state.params, offset)
    n_params = config.motion.n_params
    n_valid = jnp.where(state.measured, n_params + 2, n_valid)  # the step counted enough
    return jnp.where(state.measured, state.rho, rho), n_valid, None


def _initial_state(params0, carry0, finite_init, config: Config, max_iters: int, history: bool):
    """The state before the first step (RUNNING, or NONFINITE for a non-finite init)."""
    dtype = params0.dtype
    J = max_iters + 1
    return LoopState(
        params=params0,
        carry=carry0,
        iterations=jnp.zeros((), jnp.int32),
        status=jnp.where(finite_init, RUNNING, Status.NONFINITE).astype(jnp.int32),
        rho=jnp.asarray(jnp.inf, dtype),
        start_rho=jnp.asarray(jnp.nan, dtype),
        recent=jnp.full((CYCLE, params0.shape[0]), jnp.nan, dtype).at[-1].set(params0),
        recent_steps=jnp.full((CYCLE,), jnp.inf, dtype),
        measured=jnp.zeros((), bool),
        sums=None,
        warps=jnp.broadcast_to(config.motion.matrix(params0), (J, 3, 3)) if history else None,
        rhos=jnp.full((J,), jnp.nan, dtype) if history else None,
    )


def _advance(
    state: LoopState, out: StepOutput, active, budget: Budget, config: Config, history: bool
) -> LoopState:
    """The state after one step: the stopping rule, and a stopped pair frozen. A pair whose
    step is below ``tol`` or closes a cycle keeps the parameters the step started from (the
    step is not applied), where the step measured rho and its sums; one stopped by
    ``rho_tol`` takes its step, which may be large (OpenCV's rule: rho barely moved)."""
    ok = active & ((out.status == RUNNING) | (out.status == Status.CONVERGED))
    steps = jnp.append(state.recent_steps[1:], out.dp_norm)
    back = jnp.linalg.norm(out.params - state.recent[:-1], axis=-1)  # 4, 3, 2 updates ago
    returned = jnp.min(back) < budget.tol
    small = (out.dp_norm < budget.tol) | (returned & jnp.all(steps < CYCLE_SPAN * budget.tol))
    kept = ok & small
    rho_stalled = jnp.abs(out.rho - state.rho) < budget.rho_tol
    stalled = small | rho_stalled | (out.status == Status.CONVERGED)
    status = jnp.where(
        ~active,
        state.status,
        jnp.where(ok, jnp.where(stalled, Status.CONVERGED, RUNNING), out.status),
    )
    moved = ok & ~kept
    params = jnp.where(moved, out.params, state.params)
    carry = select(moved, out.carry, state.carry)
    sums = state.sums if state.sums is None else select(kept, out.sums, state.sums)
    warps, rhos = state.warps, state.rhos
    if history:
        idx = state.iterations
        rhos = rhos.at[idx].set(jnp.where(active, out.rho, rhos[idx]))
        warps = warps.at[idx + 1].set(jnp.where(ok, config.motion.matrix(params), warps[idx + 1]))
    return LoopState(
        params,
        carry,
        state.iterations + ok.astype(jnp.int32),
        status.astype(jnp.int32),
        jnp.where(active, out.rho, state.rho),
        jnp.where(active & (state.iterations == 0), out.rho, state.start_rho),
        jnp.where(ok, jnp.concatenate([state.recent[1:], out.params[None]]), state.recent),
        jnp.where(ok, steps, state.recent_steps),
        state.measured | kept,
        sums,
        warps,
        rhos,
    )


def rho_at(
    problem: Problem, config: Config, params, offset=None
) -> tuple[Float[Array, ""], Int[Array, ""]]:
    """rho at ``params`` (NaN where undefined) and the number of valid pixels; ``offset``
    (C,), optional, near the image's mean (see :func:`ecc_jax.gram.correlation_at`)."""
    return correlation_at(problem, config.motion, params, config.interpolation, offset)


def _finish(
    problem: Problem, config: Config, state: LoopState, params0, history: bool, rho, n_valid
) -> Alignment:
    """The result from the final ``rho`` and valid pixels' count at the returned warp: the
    final status, and the filled-in history."""
    motion = config.motion
    warp = motion.matrix(state.params)
    status = jnp.where(state.status == RUNNING, Status.MAX_ITERS, state.status)
    # A warp the iterations accepted can still leave no rho, or be no alignment: say why.
    trouble = jnp.where(n_valid < motion.n_params + 2, Status.NO_OVERLAP, Status.NONFINITE)
    trouble = jnp.where(jnp.isfinite(rho), Status.DIVERGED, trouble)
    bad = ~jnp.isfinite(rho) | ran_away(problem, warp, motion.matrix(params0))
    status = jnp.where(Status.ok(status) & bad, trouble, status).astype(jnp.int32)
    warps, rhos = None, None
    if history:
        idx = jnp.arange(state.rhos.shape[0])
        after = idx[:, None, None] > state.iterations
        warps = jnp.where(after, warp, state.warps)
        rhos = jnp.where(idx >= state.iterations, rho, state.rhos)
    return Alignment(warp, state.params, rho, state.iterations, status, warps, rhos)


# A warp that, relative to its start, changes the template's area by more than this factor
# either way, or stretches one direction this much more than another, ran away (measured
# at the template centre; cli/rule.py has the measurement behind both).
MAX_AREA_CHANGE = 4.0
MAX_STRETCH = 4.0


class Footprint(NamedTuple):
    """How a warp moves the template centre, next to its start warp (scalars, ``point`` (2,)).

    Attributes:
        point: (x, y) where the warp maps the template centre.
        area: the factor by which its local affine part there, relative to the start's,
            changes areas; negative where it mirrors the template (no iteration reaches
            that from its start without passing through a singular warp).
        stretch: the ratio of that part's singular values (1: no shear or anisotropy).
        finite: False where a homography sends the centre to infinity or behind.
    """

    point: Float[Array, " 2"]
    area: Float[Array, ""]
    stretch: Float[Array, ""]
    finite: Bool[Array, ""]


def footprint(W: Float[Array, "3 3"], W0: Float[Array, "3 3"], centre) -> Footprint:
    """The :class:`Footprint` of ``W`` next to ``W0`` (both template -> image) at ``centre``."""
    point, jacobian, finite = _local_affine(W, jnp.asarray(centre, W.dtype))
    _, start, start_finite = _local_affine(W0, jnp.asarray(centre, W.dtype))
    relative = jacobian @ jnp.linalg.inv(start)
    singular = jnp.linalg.svd(relative, compute_uv=False)
    stretch = singular[0] / jnp.maximum(singular[1], jnp.finfo(W.dtype).tiny)
    area = jnp.linalg.det(relative)
    return Footprint(point, area, stretch, finite & start_finite & jnp.isfinite(area))


def footprint_checks(
    found: Footprint,
    image_shape: tuple[int, int],
    max_area: float = MAX_AREA_CHANGE,
    max_stretch: float = MAX_STRETCH,
) -> tuple[Bool[Array, ""], Bool[Array, ""], Bool[Array, ""]]:
    """Whether ``found.point`` lies inside the (H, W) image, its area change is within
    ``max_area`` either way (and not a mirroring), and its stretch at most ``max_stretch``:
    the runaway rule's three tests (the library's and the CLI's)."""
    height, width = image_shape
    x, y = found.point
    inside = (x >= 0) & (y >= 0) & (x <= width - 1) & (y <= height - 1)
    area_ok = (found.area >= 1 / max_area) & (found.area <= max_area)
    return inside, area_ok, found.stretch <= max_stretch


def ran_away(problem: Problem, W: Float[Array, "3 3"], W0: Float[Array, "3 3"]) -> Bool[Array, ""]:
    """Whether ``W`` is no alignment next to its start ``W0`` (status DIVERGED): it maps the
    template centre outside the image or to infinity, mirrors the template, or changes
    the area more than ``MAX_AREA_CHANGE`` either way or stretches more than
    ``MAX_STRETCH`` there."""
    found = footprint(W, W0, jnp.max(problem.grid, axis=0) / 2)  # grid: 0..w-1, 0..h-1
    inside, area_ok, stretch_ok = footprint_checks(found, problem.image.shape[:2])
    return ~(found.finite & inside & area_ok & stretch_ok)


def _local_affine(W: Float[Array, "3 3"], point: Float[Array, " 2"]):
    """Where ``W`` maps the (x, y) ``point``, its 2x2 Jacobian there, and whether both are
    finite (False where a homography sends the point to infinity or behind)."""
    q = W @ jnp.append(point, 1.0)
    ahead = q[2] > 0
    z = jnp.where(ahead, q[2], 1)
    mapped = q[:2] / z
    jacobian = (W[:2, :2] - jnp.outer(mapped, W[2, :2])) / z
    return mapped, jacobian, ahead & jnp.all(jnp.isfinite(jacobian))
