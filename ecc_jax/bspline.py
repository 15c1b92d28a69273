"""The cubic B-spline free-form motion: a dense point map with a sparse, separable Jacobian.

A template pixel ``p = (x, y)`` goes to the image point ``p + d(p)``, with ``d`` a
tensor-product cubic B-spline (Rueckert et al. 1999, doi:10.1109/42.796284) of a grid of
control displacements ``c[i, j] = (dx, dy)`` (pixels):

    d(x, y) = sum_ij By_i(y) Bx_j(x) c[i, j].

A grid of ``(gy, gx)`` *cells* over an (H, W) template has ``(gy + 3, gx + 3)`` nodes,
node ``(i, j)`` at ``((j - 1) s_x, (i - 1) s_y)`` with spacing ``s = (side - 1) / cells``
(one node beyond the template on every side, so that every pixel sees four per axis).
``By_i(y) = beta3(y / s_y - (i - 1))`` with ``beta3`` the centred cubic B-spline.

The motion is linear in the control displacements, so the ECC step of Theorem I applies
unchanged, and it contains every affine warp: cubic B-splines reproduce linear functions
exactly, with the function's values at the nodes as coefficients
(:func:`affine_control`). The dense field follows :func:`ecc_jax.warp_field`'s convention,
``field[y, x] = (dx, dy)``; a pyramid level ``l`` (coordinates divided by ``2**l``) has the
spacing ``s / 2**l`` and the displacements ``c / 2**l``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .matrices import as_matrix3

__all__ = [
    "affine_control",
    "bending_energy",
    "bspline_basis",
    "bspline_field",
    "field_of",
    "node_positions",
]


def _beta3(t: np.ndarray) -> np.ndarray:
    t = np.abs(t)
    inner = 2 / 3 - t**2 + t**3 / 2
    outer = np.where(t < 2, (2 - t) ** 3 / 6, 0.0)
    return np.where(t < 1, inner, outer)


def bspline_basis(n: int, cells: int, spacing: float | None = None) -> np.ndarray:
    """The (n, cells + 3) weights of the nodes along one axis of n pixels.

    Args:
        n: pixels along the axis (coordinates 0 .. n - 1).
        cells: intervals between the nodes over the template's extent (>= 1).
        spacing: node spacing in pixels (default ``(n - 1) / cells``; a pyramid level
            passes the finest level's spacing divided by ``2**level``).

    Returns:
        (n, cells + 3) float64 numpy array; each row sums to 1 and has at most 4 non-zeros.

    Examples:
        >>> from ecc_jax.bspline import bspline_basis
        >>> B = bspline_basis(9, 2)
        >>> nodes = (np.arange(5) - 1) * 4.0  # spacing (9 - 1) / 2
        >>> B.shape, np.allclose(B.sum(axis=1), 1), np.allclose(B @ nodes, np.arange(9))
        ((9, 5), True, True)
    """
    s = (n - 1) / cells if spacing is None else spacing
    u = np.arange(n) / s
    return _beta3(u[:, None] - (np.arange(cells + 3)[None, :] - 1))


def bspline_field(control, shape: tuple[int, int]) -> Float[Array, "H W 2"]:
    """The dense displacement field of control displacements on an (H, W) template grid.

    Args:
        control: (gy + 3, gx + 3, 2) control displacements (dx, dy), pixels.
        shape: (H, W) of the template grid; the spacing is ``(side - 1) / cells``.

    Returns:
        (H, W, 2) field, ``field[y, x] = (dx, dy)``: template (x, y) -> image
        (x + dx, y + dy), in ``control``'s float dtype.

    Examples:
        >>> from ecc_jax.bspline import bspline_field
        >>> field = bspline_field(np.full((7, 7, 2), 1.5), (64, 48))  # a shift everywhere
        >>> field.shape, np.allclose(field, 1.5)
        ((64, 48, 2), True)
    """
    control = jnp.asarray(control)
    H, W = (int(s) for s in shape)
    By = jnp.asarray(bspline_basis(H, control.shape[0] - 3), control.dtype)
    Bx = jnp.asarray(bspline_basis(W, control.shape[1] - 3), control.dtype)
    return field_of(control, By, Bx)


def field_of(control: Float[Array, "ny nx 2"], By: Float[Array, "H ny"], Bx: Float[Array, "W nx"]):
    """``d(x, y) = sum_ij By[y, i] Bx[x, j] control[i, j]`` as an (H, W, 2) field."""
    rows = jnp.einsum("yi,ijc->yjc", By, control)  # (H, nx, 2): cheap first
    return jnp.einsum("yjc,xj->yxc", rows, Bx)


def node_positions(n: int, cells: int) -> np.ndarray:
    """The nodes' coordinates along an axis of n pixels: ``(k - 1) (n - 1) / cells``."""
    return (np.arange(cells + 3) - 1) * (n - 1) / cells


def affine_control(warp, shape: tuple[int, int], grid) -> Float[Array, "ny nx 2"]:
    """The control displacements whose field is the warp's displacement ``W(p) - p``.

    Exact for an affine warp (the spline reproduces linear maps); for a homography, the
    spline through its displacement at the nodes.

    Args:
        warp: (3, 3) or (2, 3) warp, template -> image.
        shape: (H, W) of the template grid.
        grid: (gy, gx) cells (integers >= 1).

    Returns:
        (gy + 3, gx + 3, 2) control displacements in the warp's float dtype.

    Examples:
        >>> from ecc_jax.bspline import affine_control, bspline_field
        >>> A = np.array([[1.01, 0.02, 1.5], [-0.01, 0.99, -2.0], [0.0, 0.0, 1.0]])
        >>> field = bspline_field(affine_control(A, (40, 50), (3, 4)), (40, 50))
        >>> y, x = np.mgrid[0:40, 0:50]
        >>> np.allclose(field[..., 0], 0.01 * x + 0.02 * y + 1.5, atol=1e-4)
        True
    """
    W = as_matrix3(jnp.asarray(warp))
    W = W.astype(jnp.result_type(W.dtype, jnp.float32))
    gy, gx = grid
    H, Wd = (int(s) for s in shape)
    y, x = np.meshgrid(node_positions(H, gy), node_positions(Wd, gx), indexing="ij")
    nodes = jnp.asarray(np.stack([x, y, np.ones_like(x)], axis=-1), W.dtype)
    mapped = nodes @ W.T
    return mapped[..., :2] / mapped[..., 2:] - nodes[..., :2]


def bending_energy(nodes: tuple[int, int]) -> np.ndarray:
    """The discrete bending energy of control displacements, as an (N, N) matrix.

    ``c^T R c = sum (c_xx^2 + 2 c_xy^2 + c_yy^2)`` over the lattice of ``nodes`` (ny, nx),
    with ``c_xx`` etc. the second differences of the control displacements along the
    lattice, both components; ``N = 2 ny nx`` in ``control.reshape(-1)``'s order. Affine
    fields (control displacements linear in the node index) cost nothing.

    Examples:
        >>> from ecc_jax.bspline import affine_control, bending_energy
        >>> R = bending_energy((5, 6))
        >>> c = np.asarray(affine_control(np.diag([1.1, 0.9, 1.0]), (40, 50), (2, 3)))
        >>> R.shape, bool(abs(c.reshape(-1) @ R @ c.reshape(-1)) < 1e-9)
        ((60, 60), True)
    """
    ny, nx = nodes

    def differences(n: int, order: int) -> np.ndarray:
        return np.diff(np.eye(n), n=order, axis=0)

    dyy = np.kron(differences(ny, 2), np.eye(nx))
    dxx = np.kron(np.eye(ny), differences(nx, 2))
    dxy = np.kron(differences(ny, 1), differences(nx, 1))
    scalar = dxx.T @ dxx + dyy.T @ dyy + 2 * dxy.T @ dxy
    return np.kron(scalar, np.eye(2))
