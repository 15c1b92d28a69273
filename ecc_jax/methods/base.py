"""What an alignment method is, and the pieces every method's step shares.

A method is an :class:`AbstractMethod`: an equinox Module whose pure functions the
driver (:mod:`ecc_jax.loop`) calls on one pyramid level,

* ``init(problem, config, params0) -> (data, carry)``: what stays constant over the
  iterations (``data``, e.g. a template Jacobian) and the initial value of any state a
  method carries from one iteration to the next besides the warp (``carry``, e.g.
  appearance parameters or a solver's state; None for most methods);
* ``step(problem, data, config, params, carry, active) -> StepOutput``: one iteration;
* ``fixed_point(problem, config, params) -> params``: a map of the warp parameters
  alone whose fixed point is the method's solution, for implicit differentiation
  (:mod:`ecc_jax.adjoint`). By default it is one ``step`` from a fresh ``init``; a
  method whose carried state is part of its solution (SIC's appearance) or whose step
  depends on solver state (optimistix) overrides it.

The driver owns the loop, termination and status bookkeeping; a step only reports.
Every Module here is abstract or final. A new method is a final subclass: its class
variables say what the problem must hold, and ``method=`` takes an instance (the
library's own are named in :data:`ecc_jax.methods.METHODS`).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any, NamedTuple

import equinox as eqx
import jax.numpy as jnp
from jax.scipy.linalg import cho_solve
from jaxtyping import Array, Bool, Float, Int

from ..objective import Problem, centre, correlation_of_sums, eps, no_variance
from ..results import RUNNING, Status
from ..warps import Motion

__all__ = [
    "AbstractMethod",
    "Config",
    "Correlation",
    "Sampled",
    "SpdSolver",
    "StepOutput",
    "sample_centred",
    "step_status",
    "template_jacobian",
]


@dataclass(frozen=True)
class Config:
    """The static part of an alignment (one compiled core per distinct value).

    ``method`` is the method without its arrays (they are traced): the driver puts them
    back before it calls the method.
    """

    motion: Motion
    method: AbstractMethod
    max_iters: tuple[int, ...]  # per pyramid level, coarse first
    blur_sigma: tuple[tuple[float, ...], ...]  # per level, coarse first: its stages' prefilters
    interpolation: str
    history: bool
    adjoint: str
    search: bool = False  # init="search": seed with a global translation search
    uncertainty: bool = False  # compute the covariance and corner_std of the result
    relaxation: bool = False  # the forward-additive steps' relaxation (methods/ecc.py)
    vmap_chunk: int | None = None  # pairs a chunk under vmap (ecc_jax.chunking); None: all

    @property
    def levels(self) -> int:
        return len(self.max_iters)


class StepOutput(NamedTuple):
    """One iteration's outcome.

    Attributes:
        params: (N,) the updated parameters (used when ``status`` is RUNNING or CONVERGED).
        rho: correlation at the parameters the step started from (NaN where undefined).
        dp_norm: Euclidean norm of the parameter update (the paper's stopping quantity;
            ``inf`` for an iteration that did not move the warp by design, e.g. a
            rejected trust-region step).
        status: ``RUNNING`` (-1) when the update is usable, ``CONVERGED`` when the
            method's own criterion says it is the last one, else a :class:`Status` code.
        carry: the method's state for the next iteration (None for most methods).
        sums: the forward step's :class:`Correlation` at the parameters the step started
            from, where the step has them (the forward-additive Gram steps), else None: a
            level that stops there returns them without another pass.
    """

    params: Float[Array, " N"]
    rho: Float[Array, ""]
    dp_norm: Float[Array, ""]
    status: Int[Array, ""]
    carry: Any = None
    sums: Any = None


class AbstractMethod(eqx.Module):
    """An iterative alignment method (see the module docstring for the contract).

    A subclass sets three class variables (``ClassVar[bool]``), which say what the
    driver prepares for the method in its :class:`~ecc_jax.objective.Problem`, and
    implements :meth:`init` and :meth:`step` (and, where one step from a fresh init is
    not the solution's fixed-point map, :meth:`fixed_point`). Parameters are (N,)
    arrays of the motion model ``config.motion`` in the images' float dtype; every
    function is traced (no Python control flow on values, no exceptions: report
    trouble in :attr:`StepOutput.status`).

    Attributes:
        image_gradients: the step samples the image's gradients (the problem's packed
            source then holds d/dx and d/dy after the image's channels).
        template_gradients: ``init`` needs the template's gradients
            (``problem.template_gradients``, (K, C, 2)).
        gram_step: each step is one :func:`ecc_jax.gram.forward_gram` pass (the
            compiled kernel on the CPU), so the pairs of a ``vmap`` share one call.

    Examples:
        FA-ECC that takes half of each update (a damped step), written against the
        contract:

        >>> from typing import ClassVar
        >>> from ecc_jax.methods import FaEcc
        >>> class HalfStep(ej.AbstractMethod):
        ...     image_gradients: ClassVar[bool] = True
        ...     template_gradients: ClassVar[bool] = False
        ...     gram_step: ClassVar[bool] = False
        ...
        ...     def init(self, problem, config, params0):
        ...         return FaEcc().init(problem, config, params0)
        ...
        ...     def step(self, problem, data, config, params, carry, active):
        ...         out = FaEcc().step(problem, data, config, params, carry, active)
        ...         half = params + 0.5 * (out.params - params)
        ...         return out._replace(params=half, dp_norm=0.5 * out.dp_norm)
        >>> from ecc_jax.synthetic import shaky_stack
        >>> frames, true = shaky_stack(2)
        >>> res = ej.align(frames[0], frames[1], method=HalfStep(), max_iters=100)
        >>> print(ej.Status.describe(res.status), bool(res.rho > 0.99))
        CONVERGED True
    """

    image_gradients: eqx.AbstractClassVar[bool]
    template_gradients: eqx.AbstractClassVar[bool]
    gram_step: eqx.AbstractClassVar[bool]

    @abc.abstractmethod
    def init(self, problem: Problem, config: Config, params0: Float[Array, " N"]):
        """``(data, carry)`` at the start ``params0`` of a level.

        Args:
            problem: the level's prepared pair (:class:`~ecc_jax.objective.Problem`).
            config: the static configuration (:class:`Config`: motion, interpolation...).
            params0: (N,) the start parameters.

        Returns:
            ``data``, a pytree constant over the level's iterations (e.g. a template
            Jacobian; None if nothing), and ``carry``, the initial state the method
            carries between iterations besides the warp (None for most methods).

        Examples:
            >>> from ecc_jax.methods import Config, FaEcc
            >>> from ecc_jax.objective import build_problem
            >>> from ecc_jax.synthetic import shaky_stack
            >>> frames, _ = shaky_stack(2)
            >>> problem = build_problem(
            ...     frames[0][..., None], frames[1][..., None], None, None, blur_sigma=0.0,
            ...     interpolation="linear", image_gradients_needed=True,
            ...     template_gradients_needed=False)
            >>> motion = ej.get_motion("affine")
            >>> config = Config(motion, FaEcc(), (20,), ((0.0,),), "linear", False, "implicit")
            >>> p0 = motion.identity_params()
            >>> data, carry = FaEcc().init(problem, config, p0)
            >>> carry is None
            True
        """

    @abc.abstractmethod
    def step(
        self,
        problem: Problem,
        data,
        config: Config,
        params: Float[Array, " N"],
        carry,
        active: Bool[Array, ""],
    ) -> StepOutput:
        """One iteration from ``params``.

        Args:
            problem: the level's prepared pair.
            data: what :meth:`init` returned first.
            config: the static configuration.
            params: (N,) the current parameters.
            carry: the method's state from the previous step (or :meth:`init`).
            active: () bool, False for a pair that has stopped (in a ``vmap`` it keeps
                stepping with the others): its output is discarded, so the step may
                skip the pair's work.

        Returns:
            A :class:`StepOutput`: the new parameters, rho at ``params``, the update's
            norm, a status (``RUNNING`` = -1 for a usable update) and the next carry.

        Examples:
            >>> from ecc_jax.methods import Config, FaEcc
            >>> from ecc_jax.objective import build_problem
            >>> from ecc_jax.synthetic import shaky_stack
            >>> frames, _ = shaky_stack(2)
            >>> problem = build_problem(
            ...     frames[0][..., None], frames[1][..., None], None, None, blur_sigma=0.0,
            ...     interpolation="linear", image_gradients_needed=True,
            ...     template_gradients_needed=False)
            >>> motion = ej.get_motion("affine")
            >>> config = Config(motion, FaEcc(), (20,), ((0.0,),), "linear", False, "implicit")
            >>> p0 = motion.identity_params()
            >>> data, carry = FaEcc().init(problem, config, p0)
            >>> out = FaEcc().step(problem, data, config, p0, carry, jnp.asarray(True))
            >>> print(int(out.status), out.params.shape, bool(out.rho > 0.9))
            -1 (6,) True
        """

    def fixed_point(
        self, problem: Problem, config: Config, params: Float[Array, " N"]
    ) -> Float[Array, " N"]:
        """A map whose fixed point is the solution: by default one step from a fresh init.

        The implicit adjoint (``adjoint="implicit"``) differentiates the solution
        ``p* = fixed_point(p*)`` through it.

        Args:
            problem: the finest level's prepared pair.
            config: the static configuration.
            params: (N,) parameters.

        Returns:
            (N,) the map's value at ``params``.

        Examples:
            >>> from ecc_jax.methods import Config, FaEcc
            >>> from ecc_jax.objective import build_problem
            >>> from ecc_jax.synthetic import shaky_stack
            >>> frames, _ = shaky_stack(2)
            >>> problem = build_problem(
            ...     frames[0][..., None], frames[1][..., None], None, None, blur_sigma=0.0,
            ...     interpolation="linear", image_gradients_needed=True,
            ...     template_gradients_needed=False)
            >>> motion = ej.get_motion("affine")
            >>> config = Config(motion, FaEcc(), (20,), ((0.0,),), "linear", False, "implicit")
            >>> p0 = motion.identity_params()
            >>> data, carry = FaEcc().init(problem, config, p0)
            >>> out = FaEcc().step(problem, data, config, p0, carry, jnp.asarray(True))
            >>> bool(jnp.allclose(FaEcc().fixed_point(problem, config, p0), out.params))
            True
        """
        data, carry = self.init(problem, config, params)
        return self.step(problem, data, config, params, carry, jnp.asarray(True)).params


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


# ----------------------------------------------------------------------------- shared checks
def is_flat(x_bar: Float[Array, "K C"], x: Float[Array, "K C"], valid) -> Bool[Array, ""]:
    """True when a centred signal has no variance above rounding level (:func:`no_variance`)."""
    peak = jnp.max(jnp.where(valid[:, None], jnp.abs(x), 0))
    return no_variance(jnp.sum(x_bar * x_bar), valid.sum(), peak**2)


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

    def swapped(self) -> Correlation:
        """The same sums with the roles of ``a`` and ``b`` exchanged."""
        return self._replace(G_a=self.G_b, G_b=self.G_a, a_norm2=self.b_norm2, b_norm2=self.a_norm2)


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
        """The correlation at the sampled warp (NaN where a side is flat)."""
        t, i = self.t_bar, self.i_bar
        return correlation_of_sums(jnp.sum(t * i), jnp.sum(t * t), jnp.sum(i * i))


def sample_centred(problem: Problem, config: Config, p: Float[Array, " N"]) -> Sampled:
    """Step S1 of Table I: warp the image, centre both vectors over the valid pixels."""
    values, valid = problem.sample(config.motion.matrix(p), config.interpolation)
    warped = values[:, : problem.n_channels]
    t_bar, i_bar = centre(problem.template, valid), centre(warped, valid)
    flat = is_flat(t_bar, problem.template, valid) | is_flat(i_bar, warped, valid)
    finite = finite_where(valid, problem.template, values)
    return Sampled(values, valid, t_bar, i_bar, finite, flat)
