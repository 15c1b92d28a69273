"""The implicit adjoint: derivatives of an alignment by the implicit function theorem.

The iterations are not differentiated. At the returned solution ``root = (params,
rho)`` a residual ``F(root; inputs)`` is zero: the method's fixed-point displacement
``fixed_point(params) - params`` (:meth:`~ecc_jax.methods.AbstractMethod.fixed_point`)
and rho's own definition, on the finest level. The implicit function theorem gives

    d root = -(dF / d root)^-1 (dF / d inputs) d inputs,

a ``jax.custom_jvp`` (forward and reverse mode; memory independent of the iteration
count) whose linear solve is lineax's SVD. A pair that failed (NONFINITE, DEGENERATE,
NO_OVERLAP) gets ``F = root - returned``: a zero derivative, never NaN.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
from jaxtyping import Array, Float

from .results import Alignment

__all__ = [
    "failed_pair_residual",
    "implicit_solve",
    "params_and_rho",
    "stand_in",
    "stand_in_unless",
]

# residual(root, result, inputs) -> F, a pytree like root
Residual = Callable[[tuple[Array, Array], Alignment, object], tuple[Array, Array]]


def params_and_rho(result: Alignment) -> tuple[Array, Array]:
    """The root of a matrix motion's alignment: ``(params, rho)``."""
    return result.params, result.rho


@eqx.filter_custom_jvp
def implicit_solve(
    inputs,
    *,
    solve: Callable[[object], Alignment],
    residual: Residual,
    root_of: Callable = params_and_rho,
):
    """``solve(inputs)``, whose root fields (``root_of``: ``params`` and ``rho``) carry the
    implicit derivative.

    Args:
        inputs: a pytree of the traced inputs (what is differentiated).
        solve: the alignment, ``inputs -> result`` (an :class:`~ecc_jax.Alignment`, or any
            ``eqx.Module`` result that ``root_of`` reads).
        residual: ``F(root, result, inputs)``, zero at ``root = root_of(result)``,
            differentiable in ``root`` and ``inputs``.
        root_of: ``result -> root``, a tuple of the result's fields (default
            ``(result.params, result.rho)``).

    The other fields of the result get a zero derivative.
    """
    return solve(inputs)


@implicit_solve.def_jvp
def _implicit_jvp(primals, tangents, *, solve, residual, root_of=params_and_rho):
    (inputs,), (d_inputs,) = primals, tangents
    result = solve(inputs)
    root = root_of(result)
    _, rhs = eqx.filter_jvp(lambda x: residual(root, result, x), (inputs,), (d_inputs,))
    operator = lx.JacobianLinearOperator(lambda r, _: residual(r, result, inputs), root)
    d_root = lx.linear_solve(operator, rhs, lx.SVD()).value
    d_result = jax.tree.map(lambda _: None, result)
    d_result = eqx.tree_at(
        root_of, d_result, jax.tree.map(jnp.negative, d_root), is_leaf=lambda x: x is None
    )
    return result, d_result


def failed_pair_residual(
    ok, displacement, rho_gap, root, returned
) -> tuple[Float[Array, " *shape"], Float[Array, ""]]:
    """``F`` where ``ok``, else ``root - returned`` (a zero derivative); ``root`` and
    ``returned`` are ``(params, rho)`` pairs (params of any shape)."""
    (params, rho), (returned_params, returned_rho) = root, returned
    return (
        jnp.where(ok, displacement, params - returned_params),
        jnp.where(ok, rho_gap, rho - returned_rho),
    )


def stand_in_unless(ok, images, params, identity):
    """``(images, params)``, or where not ``ok`` a textured pair aligned at ``identity``.

    Reverse mode sends zero cotangents into the branch a ``where`` drops; they stay zero
    only if that branch is finite, so a failed pair's residual is evaluated on this.
    ``images`` is ``(template (Ht, Wt, C), image (H, W, C), template_mask, image_mask)``.
    """
    template, image, template_mask, image_mask = images
    template, image = stand_in(ok, template), stand_in(ok, image)
    template_mask = None if template_mask is None else jnp.where(ok, template_mask, True)
    image_mask = None if image_mask is None else jnp.where(ok, image_mask, True)
    return type(images)(template, image, template_mask, image_mask), jnp.where(ok, params, identity)


def stand_in(ok, image: Float[Array, "H W C"]) -> Float[Array, "H W C"]:
    """``image``, or where not ``ok`` a smooth texture (see :func:`stand_in_unless`)."""
    return jnp.where(ok, image, _texture(image.shape, image.dtype))


def _texture(shape, dtype):
    """A smooth pattern with gradients in every direction, (H, W, C)."""
    y, x = jnp.meshgrid(
        jnp.arange(shape[0], dtype=dtype), jnp.arange(shape[1], dtype=dtype), indexing="ij"
    )
    pattern = jnp.sin(0.3 * x) + jnp.cos(0.23 * y) + 0.5 * jnp.sin(0.11 * (x + 2 * y))
    return jnp.broadcast_to(pattern[..., None], shape)
