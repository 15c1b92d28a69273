"""Stacks aligned by B-spline fields: ``align_stack(..., freeform=...)`` and its resumable CSV.

Every frame gets :func:`ecc_jax.align_freeform` directly (no global alignment first: the
field contains every affine warp), from the control displacements of the run's tracking
warp (:func:`ecc_jax.bspline.affine_control`); the template's levels are computed once per
chunk and shared by its frames. The stack's CSV holds, per frame, the least-squares affine
fit of the field over the reference grid (its ``warps``: what tracking and ``on_failure``
use), the finest level's rho, status and iterations. The control displacements go to a
second CSV beside it, ``<csv stem>.freeform.csv``: a first line ``# ecc_jax.align_stack.freeform
{settings JSON}`` (the run's settings), a header ``frame,c00_dx,c00_dy,c01_dx,...`` (the
nodes row-major, ``c<i><j>``, the indices zero-padded to one width on grids of more than
10 nodes a side) and one row per frame, floats as ``repr``. It is written before the stack's
CSV, chunk by chunk, and resumed with it (:class:`~.side.SideTables`).
:meth:`FreeformStackAlignment.field` rebuilds a frame's dense field.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P

from ..bspline import affine_control, bspline_basis, bspline_field, node_positions
from ..checks import SEARCH, check_grid, check_int, check_mask, check_nonnegative
from ..freeform import FREEFORM_DEFAULTS, FREEFORM_TOL, _options, align_to_levels, template_levels
from ..sampling import as_image, float_dtype, warp_field
from .chunks import Run
from .mesh import AXIS
from .options import MASKS, non_rigid_options
from .side import SideTables, table_fields
from .table import StackAlignment

__all__ = ["FreeformStackAlignment"]

FREEFORM_TAG = "# ecc_jax.align_stack.freeform "
FREEFORM_OPTIONS = {**FREEFORM_DEFAULTS, "tol": FREEFORM_TOL}  # align_stack's freeform keys


def check_freeform(freeform) -> dict:
    """``align_stack``'s ``freeform``: (gy, gx), ``"GYxGX"`` or a dict of
    :func:`ecc_jax.align_freeform` options (``grid``, ``levels``, ``blur_sigma``,
    ``max_iters``, ``tol``, ``smoothness``), as a JSON dict with every option. ValueError
    naming it otherwise."""
    options = non_rigid_options(freeform, "freeform", FREEFORM_OPTIONS)
    try:
        grid = list(check_grid(options["grid"]))
    except ValueError:
        grid = options["grid"]
        raise ValueError(f"freeform's grid must be a pair (gy, gx), got {grid!r}") from None
    levels = options["levels"]
    if not (isinstance(levels, str) and levels == "auto"):
        levels = check_int(levels, "freeform's levels", 1)
    return {
        "grid": grid,
        "levels": levels,
        "blur_sigma": check_nonnegative(options["blur_sigma"], "freeform's blur_sigma"),
        "max_iters": check_int(options["max_iters"], "freeform's max_iters", 0),
        "tol": check_nonnegative(options["tol"], "freeform's tol"),
        "smoothness": check_nonnegative(options["smoothness"], "freeform's smoothness"),
    }


def _check_align_options(motion, align_kwargs: dict) -> None:
    """With ``freeform``, the only align options are the masks and ``motion`` is affine."""
    other = sorted(set(align_kwargs) - set(MASKS))
    if other:
        raise ValueError(
            f"with freeform, align_stack takes no align option but {list(MASKS)}, got "
            f"{other}: the B-spline's options go in the freeform dict"
        )
    if motion != "affine":
        raise ValueError(
            f"with freeform, motion must be 'affine' (the warps are the fields' affine "
            f"least-squares fits), got {motion!r}"
        )


@dataclasses.dataclass(frozen=True, eq=False)
class FreeformStackAlignment(StackAlignment):
    """:class:`~ecc_jax.StackAlignment` of a run with ``freeform=``: each frame's B-spline field.

    ``rho``, ``status`` and ``iterations`` are those of :func:`ecc_jax.align_freeform`'s
    finest level; ``warps`` the least-squares affine fit of each field over the reference
    grid (a failed frame: its fallback warp); ``corner_std`` NaN. The grid and the options
    are in ``settings["freeform"]``.

    Attributes:
        control: (N, gy + 3, gx + 3, 2) float64 control displacements (dx, dy), px
            (``control`` of :class:`~ecc_jax.FreeformAlignment`); a failed frame holds
            those of its fallback warp (:func:`ecc_jax.bspline.affine_control`).

    Examples:
        >>> from ecc_jax.synthetic import nonrigid_stack
        >>> frames, true = nonrigid_stack(3, 96)
        >>> res = ej.align_stack(frames, freeform=(3, 3), batch_size=3, progress=False)
        >>> res.warps.shape, res.control.shape, res.settings["freeform"]["grid"]
        ((3, 3, 3), (3, 6, 6, 2), [3, 3])
        >>> res.field(2).shape  # frame 2's dense field (dx, dy) in px
        (96, 96, 2)
    """

    control: np.ndarray | None = None

    def field(self, k: int) -> np.ndarray:
        """Frame ``k``'s dense displacement: the B-spline of ``control[k]`` on the reference grid.

        Args:
            k: index of the frame.

        Returns:
            (h, w, 2) float64, ``field[y, x] = (dx, dy)``: reference (x, y) -> frame
            (x + dx, y + dy), as :func:`ecc_jax.bspline_field` of ``control[k]``.

        Examples:
            >>> from ecc_jax.synthetic import nonrigid_stack
            >>> frames, true = nonrigid_stack(3, 96)  # frame 0 -> frame i through true[i]
            >>> res = ej.align_stack(frames, freeform=(3, 3), batch_size=3, progress=False)
            >>> inside = np.s_[24:-24, 24:-24]  # a cell from the border
            >>> bool(np.sqrt(np.mean((res.field(2) - true[2])[inside] ** 2)) < 0.1)  # px RMS
            True
        """
        control = np.asarray(self.control[k], np.float64)
        H, W = self.settings["freeform"]["shape"]
        By = bspline_basis(H, control.shape[0] - 3)
        Bx = bspline_basis(W, control.shape[1] - 3)
        return np.stack([By @ control[..., c] @ Bx.T for c in (0, 1)], axis=-1)


# ----------------------------------------------------------------------------- the geometry
def affine_fit(control, shape: tuple[int, int]):
    """The least-squares affine warps (..., 3, 3) of the fields of ``control`` (..., ny, nx,
    2) over the (h, w) grid: ``W`` minimising ``sum_p |W p - (p + d(p))|^2``.

    In coordinates centred on the grid the normal equations are diagonal, and each sum of
    the field is a separable sum of the basis times the control displacements (exact, no
    dense field).
    """
    H, W = shape
    By, Bx = bspline_basis(H, control.shape[-3] - 3), bspline_basis(W, control.shape[-2] - 3)
    centre = np.array([(W - 1) / 2, (H - 1) / 2])
    u, v = np.arange(W) - centre[0], np.arange(H) - centre[1]
    ey, ex = By.sum(axis=0), Bx.sum(axis=0)
    weights = np.stack(
        [
            np.outer(ey, Bx.T @ u) / (H * (u @ u)),  # d/dx of the fit
            np.outer(By.T @ v, ex) / (W * (v @ v)),  # d/dy
            np.outer(ey, ex) / (H * W),  # its value at the centre
        ]
    )
    coef = jnp.einsum("kij,...ijc->...ck", jnp.asarray(weights, control.dtype), control)
    A = coef[..., :2]  # (..., 2, 2): d(dx, dy) / d(x, y)
    t = coef[..., 2] - A @ jnp.asarray(centre, control.dtype)
    top = jnp.concatenate([jnp.eye(2, dtype=control.dtype) + A, t[..., None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0, 0, 1], control.dtype), (*top.shape[:-2], 1, 3))
    return jnp.concatenate([top, bottom], axis=-2)


def controls_of(warps: np.ndarray, shape: tuple[int, int], grid) -> np.ndarray:
    """:func:`ecc_jax.bspline.affine_control` of warps (F, 3, 3) on the host, float64."""
    (H, W), (gy, gx) = shape, grid
    y, x = np.meshgrid(node_positions(H, gy), node_positions(W, gx), indexing="ij")
    nodes = np.stack([x, y, np.ones_like(x)], axis=-1)
    mapped = np.einsum("fab,ijb->fija", warps, nodes)
    return mapped[..., :2] / mapped[..., 2:] - nodes[..., :2]


# ----------------------------------------------------------------------------- the run
class FreeformRun(Run):
    """:class:`~ecc_jax.stack.chunks.Run` with :func:`ecc_jax.align_freeform` for every frame."""

    def __init__(self, freeform, *args):
        self.freeform = check_freeform(freeform)
        _, _, motion, *_, align_kwargs = args
        _check_align_options(motion, align_kwargs)
        super().__init__(*args)
        options = {k: v for k, v in self.freeform.items() if k != "grid"}
        static, self.tol = _options(self.grid, grid=self.freeform["grid"], **options)
        static["search"] = dict(self.options).get("init") == SEARCH  # each frame its own
        self.static = tuple(sorted(static.items()))

    def _settings(self, motion, reference, init, options: dict) -> dict:
        settings = super()._settings(motion, reference, init, options)
        return {**settings, "freeform": {**self.freeform, "shape": list(self.grid)}}

    def _dispatch(self, frames: np.ndarray):
        return _freeform_sharded(
            *self._inputs(frames), self.tol, mesh=self.mesh.mesh, static=self.static
        )

    def _rows(self, arrays: list[np.ndarray]) -> FreeformStackAlignment:
        rigid = super()._rows(arrays)  # the affine fits, failed frames with their fallback
        control = arrays[5].astype(np.float64)
        failed = ~rigid.ok
        if failed.any():
            control[failed] = controls_of(rigid.warps[failed], self.grid, self.freeform["grid"])
        return FreeformStackAlignment(**table_fields(rigid), control=control)

    def _motion(self, rows: FreeformStackAlignment) -> np.ndarray:
        return rows.control

    def _warped(self, frames: np.ndarray, motion: np.ndarray) -> np.ndarray:
        mesh = self.mesh
        controls = mesh.rows(motion, float_dtype(frames.dtype))
        options = dict(shape=tuple(self.grid), interpolation=self.interpolation)
        aligned = _warp_by_controls(mesh.rows(frames), controls, np.nan, **options)
        return mesh.gather([aligned], len(frames))[0]


@partial(jax.jit, static_argnames=("mesh", "static"))
def _freeform_sharded(template, frames, inits, masks, tol, *, mesh, static: tuple):
    """:func:`ecc_jax.align_freeform` of each frame (rows split over ``mesh``) from its start
    warp: the affine fit, rho, status, iterations and corner_std (NaN), then the control."""
    s = dict(static)
    cells, blur_sigma = s["cells"], s["blur_sigma"]

    def per_device(frames, inits):
        t = as_image(template, "reference")
        dtype = jnp.result_type(t.dtype, float_dtype(frames.dtype))
        shape = t.shape[:2]
        t_mask = check_mask(masks.get("template_mask"), shape, "template_mask")
        i_mask = check_mask(masks.get("image_mask"), frames.shape[1:3], "image_mask")
        sides = template_levels(
            t.astype(dtype), t_mask, cells, s["levels"], blur_sigma, s["smoothness"]
        )

        def one(x):
            frame, init = x
            image = as_image(frame, "frame").astype(dtype)
            start = SEARCH if s["search"] else affine_control(init, shape, cells).astype(dtype)
            res = align_to_levels(
                sides, image, i_mask, start, tol, blur_sigma, max_iters=s["max_iters"]
            )
            corner_std = jnp.full(4, jnp.nan, res.rho.dtype)
            warp = affine_fit(res.control, shape)
            return warp, res.rho, res.status, res.iterations[-1], corner_std, res.control

        if jax.default_backend() == "cpu":  # one frame after another, as align_freeform_batch
            return jax.lax.map(one, (frames, inits))
        return jax.vmap(one)((frames, inits))

    rows = P(AXIS)
    return jax.shard_map(
        per_device, mesh=mesh, in_specs=(rows, rows), out_specs=rows, check_vma=False
    )(frames, inits)


@partial(jax.jit, static_argnames=("shape", "interpolation"))
def _warp_by_controls(frames, controls, fill, *, shape, interpolation):
    """Each frame warped by the field of its control displacements (:func:`ecc_jax.warp_field`)."""

    def one(pair):
        frame, control = pair
        field = bspline_field(control, shape)
        return warp_field(frame, field, interpolation=interpolation, fill=fill)

    if jax.default_backend() == "cpu":  # one frame after another: vmapped gathers are slower
        return jax.lax.map(one, (frames, controls))
    return jax.vmap(one)((frames, controls))


# ----------------------------------------------------------------------------- the tables
class FreeformTables(SideTables):
    """The stack CSV and the control CSV beside it (:class:`~.side.SideTables`)."""

    tag = FREEFORM_TAG
    suffix = ".freeform.csv"
    holds = "the control displacements"
    fields = ("control",)
    result_type = FreeformStackAlignment

    def _nodes(self) -> tuple[int, int]:
        gy, gx = self.settings["freeform"]["grid"]
        return gy + 3, gx + 3

    def columns(self) -> list[str]:
        ny, nx = self._nodes()
        width = len(str(max(ny, nx) - 1))
        nodes = [f"c{i:0{width}d}{j:0{width}d}" for i in range(ny) for j in range(nx)]
        return ["frame", *(f"{node}_{c}" for node in nodes for c in ("dx", "dy"))]

    def format_rows(self, part: dict, first: int) -> str:
        control = part["control"]
        values = control.reshape(len(control), -1).astype(np.float64).tolist()
        return "".join(f"{first + k},{','.join(map(repr, row))}\n" for k, row in enumerate(values))

    def parse(self, rows: list[list[str]]) -> dict:
        values = np.array([[float(v) for v in row] for row in rows], np.float64)
        return {"control": values.reshape(len(rows), *self._nodes(), 2)}

    def empty(self) -> dict:
        return {"control": np.zeros((0, *self._nodes(), 2))}


# ----------------------------------------------------------------------------- warping
def warp_freeform_stack(
    stack, res: FreeformStackAlignment, interpolation: str, fill, batch_size: int
):
    """:func:`ecc_jax.warp_stack` of a freeform run: each frame sampled at (x, y) + its field."""
    shape = tuple(res.settings["freeform"]["shape"])
    dtype = float_dtype(stack.dtype)
    for i, j in stack.chunks(0, batch_size):
        frames = jnp.asarray(stack.read(i, j), dtype)
        controls = jnp.asarray(res.control[i:j], dtype)
        options = dict(shape=shape, interpolation=interpolation)
        yield np.asarray(_warp_by_controls(frames, controls, fill, **options))
