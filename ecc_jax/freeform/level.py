"""One pyramid level of :func:`ecc_jax.align_freeform`: the template's side, the sampling,
the FA-ECC step on the control displacements and the level's iterations.

A :class:`Level` holds what every iteration and every image aligned to the template share (the
centred template, its mask, the bases, the factored Gram matrix plus penalty); a
:class:`Source` is one image packed for sampling. :func:`iterate` runs a level from a start to
its stopping rule and returns a status, as :mod:`ecc_jax.loop` does for the matrix motions.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ..bspline import bending_energy, bspline_basis, field_of
from ..methods.base import SpdSolver, step_status
from ..methods.ecc import ecc_perturbation
from ..objective import correlation_of_sums, no_variance
from ..results import RUNNING, Status

HESSIAN_DAMPING = 1e-4  # of the mean diagonal: nodes that no valid pixel sees stay put


class Level(NamedTuple):
    """One pyramid level's template side: what every iteration and every frame shares."""

    template: Float[Array, "C H W"]  # prefiltered, channels first
    mask: Bool[Array, "H W"]
    By: Float[Array, "H ny"]
    Bx: Float[Array, "W nx"]
    hessian: SpdSolver  # of the template's Gram matrix plus the penalty
    penalty: Float[Array, "N N"]  # the bending energy's, in the Gram matrix's units
    variance: Float[Array, ""]  # the template's sum of squares about its means
    peak2: Float[Array, ""]  # its largest square (the rounding scale of its sums)


class Source(NamedTuple):
    """An image packed for :func:`sample_bilinear`, padded by one pixel."""

    planes: Float[Array, "C Hp Wp"]  # less its mean, zero where invalid, edge-padded
    invalid: Float[Array, "Hp Wp"] | None  # 1 = invalid pixel (padding too); None: all valid


def source_of(image: Float[Array, "H W C"], mask: Bool[Array, "H W"] | None) -> Source:
    """Pack an image and its mask (None: all valid), less its mean (ECC ignores offsets;
    the one-pass sums of a step then lose no precision to it)."""
    planes = jnp.moveaxis(image, -1, 0)
    valid = jnp.ones(planes.shape[1:], bool) if mask is None else mask
    offset = jnp.sum(planes * valid, axis=(1, 2), keepdims=True) / jnp.maximum(valid.sum(), 1)
    planes = (planes - offset) * valid
    planes = jnp.pad(planes, ((0, 0), (1, 1), (1, 1)), "edge")
    if mask is None:
        return Source(planes, None)
    return Source(planes, jnp.pad((~mask).astype(image.dtype), 1, constant_values=1))


def image_gradients(planes: Float[Array, "C H W"]):
    """(d/dx, d/dy) of channel-first planes, as :func:`ecc_jax.image_gradients`."""
    return jnp.gradient(planes, axis=2), jnp.gradient(planes, axis=1)


def sample_bilinear(source: Source, points: Float[Array, "K 2"]):
    """Bilinear samples of every plane at points (K, 2) = (x, y): (P, K), and their
    validity (K,): every tap of non-zero weight an in-bounds valid pixel (the rule of
    :func:`ecc_jax.sampling.sample_planes`, with the invalidity gathered only for a mask).
    """
    P, Hp, Wp = source.planes.shape
    first = jnp.floor(points)
    t = points - first
    # The last cell starts on the last row or column but one (W - 2 = Wp - 4); a point on
    # the last row or column itself (t == 0) has its zero-weight taps in the padding.
    last = jnp.asarray([Wp - 4, Hp - 4], points.dtype) + (t == 0)
    inside = jnp.all((first >= 0) & (first <= last), axis=1)
    # Each cell's top-left tap (row, column) in the padded planes; outside, the padding's.
    corner = jnp.where(inside[:, None], first[:, ::-1] + 1, 0).astype(jnp.int32)
    tx, ty = t[:, 0], t[:, 1]
    values = _mix_cells(source.planes, corner, tx, ty)
    if source.invalid is None:
        return values, inside
    return values, inside & (_mix_cells(source.invalid[None], corner, tx, ty)[0] == 0)


def _mix_cells(planes, corner, tx, ty):
    """(P, K): each plane's 2x2 cell at ``corner`` (K, 2) = (row, column), mixed by the
    fractions ``tx``, ``ty`` (K,). One gather of whole cells (XLA's CPU loop then copies
    2x2 blocks, cheaper than four gathers of single taps and their four flat indices)."""
    numbers = jax.lax.GatherDimensionNumbers(
        offset_dims=(1, 2, 3), collapsed_slice_dims=(), start_index_map=(1, 2)
    )
    shape = (planes.shape[0], 2, 2)
    cells = jax.lax.gather(planes, corner, numbers, shape, mode="promise_in_bounds")
    tx, ty = tx[:, None], ty[:, None]
    top = cells[..., 0, 0] + tx * (cells[..., 0, 1] - cells[..., 0, 0])
    bottom = cells[..., 1, 0] + tx * (cells[..., 1, 1] - cells[..., 1, 0])
    return (top + ty * (bottom - top)).T


def _basis_gram(blocks, By, Bx):
    """``sum_p By_i By_k Bx_j Bx_l A_p`` for A (H, W): an (ny, nx, ny, nx) block."""
    ny, nx = By.shape[1], Bx.shape[1]
    By2 = (By[:, :, None] * By[:, None, :]).reshape(By.shape[0], -1)
    Bx2 = (Bx[:, :, None] * Bx[:, None, :]).reshape(Bx.shape[0], -1)
    S = By2.T @ blocks @ Bx2  # (ny ny, nx nx)
    return S.reshape(ny, ny, nx, nx).transpose(0, 2, 1, 3)


def _project(By, X, Bx):
    """``By^T X_c Bx`` summed over channels: X (C, H, W) -> (ny, nx)."""
    return By.T @ jnp.sum(X, axis=0) @ Bx


def template_level(template, mask, spacing, cells, smoothness: float) -> Level:
    """The template side of one level: the template's Gram matrix over its valid pixels.

    ``G_t^T G_t`` with ``G_t`` the column-centred Jacobian of the template (its gradients
    times the basis), in the parameter order of ``control.reshape(-1)`` (ny, nx, 2).
    """
    H, W = template.shape[:2]
    dtype = template.dtype
    By = jnp.asarray(bspline_basis(H, cells[0], spacing[0]), dtype)
    Bx = jnp.asarray(bspline_basis(W, cells[1], spacing[1]), dtype)
    planes = jnp.moveaxis(template, -1, 0)
    m = mask.astype(dtype)
    grads = tuple(g * m for g in image_gradients(planes))
    ny, nx = By.shape[1], Bx.shape[1]
    gram = [[_basis_gram(jnp.sum(gc * gd, axis=0), By, Bx) for gd in grads] for gc in grads]
    hessian = jnp.stack([jnp.stack(row, axis=-1) for row in gram], axis=2)  # (ny nx 2 ny nx 2)
    hessian = hessian.reshape(2 * ny * nx, 2 * ny * nx)
    n = jnp.maximum(m.sum(), 1)
    sums = jnp.stack([_project(By, g, Bx) for g in grads], axis=-1).reshape(-1)
    hessian = hessian - jnp.outer(sums, sums) / n
    scale = jnp.mean(jnp.diagonal(hessian))
    R = jnp.asarray(bending_energy((ny, nx)), dtype)
    penalty = smoothness * scale / jnp.mean(jnp.diagonal(R)) * R
    hessian = hessian + penalty + HESSIAN_DAMPING * scale * jnp.eye(hessian.shape[0], dtype=dtype)
    # Centred once: the one-pass sums of every step are then about a zero mean.
    centred = (planes - jnp.sum(planes * m, axis=(1, 2), keepdims=True) / n) * m
    variance, peak2 = jnp.sum(centred * centred), jnp.max(centred * centred)
    return Level(centred, mask, By, Bx, SpdSolver.of(hessian), penalty, variance, peak2)


class _Sums(NamedTuple):
    a_dot_b: Float[Array, ""]
    a_norm2: Float[Array, ""]
    b_norm2: Float[Array, ""]
    G_a: Float[Array, " N"]
    G_b: Float[Array, " N"]
    n_valid: Int[Array, ""]
    finite: Bool[Array, ""]
    flat: Bool[Array, ""]


def warped_at(level: Level, source: Source, control):
    """The image warped by ``control`` onto the level's grid, (C, H, W), zero where invalid,
    and its validity (H, W) (the level's template mask included)."""
    C, H, W = level.template.shape
    y, x = jnp.meshgrid(*(jnp.arange(n, dtype=control.dtype) for n in (H, W)), indexing="ij")
    d = field_of(control, level.By, level.Bx)
    points = jnp.stack([x + d[..., 0], y + d[..., 1]], axis=-1).reshape(-1, 2)
    # The barrier keeps XLA from fusing the gathers into each of their consumers.
    values, valid = jax.lax.optimization_barrier(sample_bilinear(source, points))
    valid = valid.reshape(H, W) & level.mask
    return jnp.where(valid, values.reshape(C, H, W), 0), valid


def centred_pair(level: Level, warped, valid):
    """The template ``a`` and the warped image ``b`` (C, H, W), centred over ``valid``
    (per channel) and zero elsewhere."""
    m = valid.astype(warped.dtype)
    n = jnp.maximum(m.sum(), 1)

    def centred(v):
        return (v - jnp.sum(v * m, axis=(1, 2), keepdims=True) / n) * m

    return centred(level.template), centred(warped)


def step_sums(level: Level, source: Source, control) -> _Sums:
    """Every sum of one FA-ECC step at ``control``: the template ``a`` and the warped image
    ``b``, both centred over the valid pixels, and their projections on the Jacobian.

    The Jacobian is the warped image's own gradient (central differences on the grid, where
    both neighbours are valid) times the basis: at a smooth, near-identity field it is the
    image's gradient at the warped points, and the truth stays a fixed point whatever the
    difference (there ``lambda a - b = 0``).
    """
    warped, valid = warped_at(level, source, control)
    gx, gy = image_gradients(warped)
    pad = jnp.pad(valid, 1)
    valid = valid & pad[1:-1, :-2] & pad[1:-1, 2:] & pad[:-2, 1:-1] & pad[2:, 1:-1]
    a, b = centred_pair(level, warped, valid)
    G_a = jnp.stack([_project(level.By, g * a, level.Bx) for g in (gx, gy)], axis=-1)
    G_b = jnp.stack([_project(level.By, g * b, level.Bx) for g in (gx, gy)], axis=-1)
    a_dot_b, a_norm2, b_norm2 = jnp.sum(a * b), jnp.sum(a * a), jnp.sum(b * b)
    n = valid.sum()
    finite = jnp.isfinite(b_norm2) & jnp.isfinite(a_dot_b) & jnp.all(jnp.isfinite(G_b))
    finite = finite & jnp.all(jnp.isfinite(control))
    flat = no_variance(b_norm2, n, jnp.max(jnp.abs(b)) ** 2) | no_variance(a_norm2, n, level.peak2)
    return _Sums(a_dot_b, a_norm2, b_norm2, G_a.reshape(-1), G_b.reshape(-1), n, finite, flat)


def step(level: Level, source, control):
    """One FA-ECC step: ``(dp (ny, nx, 2), rho at control, status)``."""
    s = step_sums(level, source, control)
    a_norm = jnp.sqrt(jnp.maximum(s.a_norm2, 0))
    to_unit = 1 / jnp.where(a_norm > 0, a_norm, 1)
    # The template's Gram matrix, scaled to the warped image's: gains cancel in the step.
    ratio = s.b_norm2 / jnp.where(level.variance > 0, level.variance, 1)
    hessian = level.hessian._replace(scale=level.hessian.scale * jnp.sqrt(ratio))
    dp, defined = ecc_perturbation(s.a_dot_b * to_unit, s.b_norm2, s.G_a * to_unit, s.G_b, hessian)
    # The penalty's gradient, in the same scaled units: ratio R c through ratio H.
    dp = dp - level.hessian.solve(level.penalty @ control.reshape(-1))
    rho = correlation_of_sums(s.a_dot_b, s.a_norm2, s.b_norm2)
    degenerate = s.flat | ~level.hessian.ok | ~defined | ~(ratio > 0)
    status = step_status(dp.shape[0], s.n_valid, s.finite, degenerate, dp)
    return dp.reshape(control.shape), rho, status


def field_change(level: Level, dp) -> Float[Array, ""]:
    """The RMS over the level's grid of the field of ``dp``, exactly: ``mean |B dp|^2``."""
    Sy = level.By.T @ level.By / level.By.shape[0]
    Sx = level.Bx.T @ level.Bx / level.Bx.shape[0]
    return jnp.sqrt(jnp.einsum("ik,ijc,jl,klc->", Sy, dp, Sx, dp))


def iterate(level: Level, source, control, tol, max_iters: int):
    """A level's iterations: ``(control, iterations, status, rho)``, rho at the start of the
    last iteration (NaN if none ran).

    Stops when the field's RMS change is below ``tol`` (CONVERGED), after ``max_iters``
    (MAX_ITERS), at a failed step (its status; ``control`` is the last good one), or when
    the field moves more than a quarter of the template's side from the start (DIVERGED).
    """
    start = control
    reach = max(level.template.shape[1:]) / 4
    By, Bx = level.By[::8], level.Bx[::8]  # the field every 8 px: where divergence shows

    def running(state):
        return state[2] == RUNNING

    def body(state):
        k, control, _, _ = state
        dp, rho, status = step(level, source, control)
        moved = control + dp
        status = jnp.where(field_change(level, dp) < tol, Status.CONVERGED, status)
        diverged = jnp.max(jnp.abs(field_of(moved - start, By, Bx))) > reach
        status = jnp.where((status <= Status.CONVERGED) & diverged, Status.DIVERGED, status)
        ok = (status == RUNNING) | (status == Status.CONVERGED)
        status = jnp.where((status == RUNNING) & (k + 1 >= max_iters), Status.MAX_ITERS, status)
        return k + 1, jnp.where(ok, moved, control), status.astype(jnp.int32), rho

    zero = jnp.full((), jnp.nan, control.dtype)
    first = jnp.where(max_iters > 0, RUNNING, Status.MAX_ITERS).astype(jnp.int32)
    k, control, status, rho = jax.lax.while_loop(
        running, body, (jnp.zeros((), jnp.int32), control, first, zero)
    )
    return control, k, status, rho
