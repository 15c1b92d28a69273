"""Stacks aligned by patches: ``align_stack(..., patches=...)`` and its resumable patch CSV.

Every frame gets :func:`ecc_jax.align_patches` (a global alignment, the run's ``motion``,
then a grid of patch alignments); the global warp, rho, status and iterations fill the
stack's CSV as for a rigid run, and the patch warps (not the dense fields) go to a second
CSV beside it, ``<csv stem>.patches.csv``: a first line ``# ecc_jax.align_stack.patches
{settings JSON}`` (the run's settings), a header ``frame`` then, for each patch ``ij``
(row-major), ``pij_m00 .. pij_m12`` (OpenCV's warpMatrix in template coordinates, 9
entries for homography patches), ``pij_rho``, ``pij_status`` and ``pij_fallback``, and one
row per frame. It is written before the stack's CSV, chunk by chunk, and resumed with it.
:meth:`PatchStackAlignment.field` rebuilds a frame's dense field (:func:`ecc_jax.patch_field`).
"""

from __future__ import annotations

import csv
import dataclasses
import io
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P

from ..checks import SEARCH, check_int
from ..patches import PATCH_ALIGN_DEFAULTS, PATCH_DEFAULTS, patch_boxes, patch_field, patches_core
from ..results import Status
from ..sampling import as_image, float_dtype, warp_field
from ..warps import MOTIONS
from .chunks import Run
from .mesh import AXIS
from .options import non_rigid_options
from .side import SideTables, table_fields
from .table import StackAlignment

__all__ = ["PatchStackAlignment"]

PATCH_TAG = "# ecc_jax.align_stack.patches "


def check_patches(patches) -> dict:
    """``align_stack``'s ``patches``: (gy, gx), ``"GYxGX"`` or a dict of
    :func:`ecc_jax.align_patches` options (``grid``, ``overlap``, ``motion``, ``min_rho``),
    as a JSON dict with every option. ValueError naming it otherwise."""
    options = non_rigid_options(patches, "patches", PATCH_DEFAULTS)
    grid = options["grid"]
    if not isinstance(grid, tuple | list) or len(grid) != 2:
        raise ValueError(f"patches' grid must be a pair (gy, gx), got {grid!r}")
    grid = [check_int(g, "patches' grid", 1) for g in grid]
    if options["motion"] not in MOTIONS:
        raise ValueError(f"patches' motion must be one of {sorted(MOTIONS)}")
    return {
        "grid": grid,
        "overlap": float(options["overlap"]),
        "motion": options["motion"],
        "min_rho": float(options["min_rho"]),
    }


@dataclasses.dataclass(frozen=True, eq=False)
class PatchStackAlignment(StackAlignment):
    """:class:`~ecc_jax.StackAlignment` of a run with ``patches=``: the per-frame patch warps too.

    ``warps``, ``rho``, ``status`` and ``iterations`` are the global alignment's (as for a
    rigid run); the patch grid (gy, gx) and its geometry are in ``settings["patches"]``.

    Attributes:
        patch_warps: (N, gy, gx, 3, 3) float64 each patch's warp, template (x, y, 1) ->
            frame coordinates (``warps`` of :class:`~ecc_jax.PatchAlignment`).
        patch_rho: (N, gy, gx) float64 each patch's rho.
        patch_status: (N, gy, gx) int32 each patch's :class:`~ecc_jax.Status`.
        patch_fallback: (N, gy, gx) bool, the patches that fell back to their neighbours.

    Examples:
        >>> from ecc_jax.synthetic import nonrigid_stack
        >>> frames, true = nonrigid_stack(3, 64)
        >>> res = ej.align_stack(frames, patches=(2, 2), batch_size=3, progress=False)
        >>> res.warps.shape, res.patch_warps.shape, res.settings["patches"]["grid"]
        ((3, 3, 3), (3, 2, 2, 3, 3), [2, 2])
        >>> res.field(2).shape  # frame 2's dense field (dx, dy) in px
        (64, 64, 2)
    """

    patch_warps: np.ndarray | None = None
    patch_rho: np.ndarray | None = None
    patch_status: np.ndarray | None = None
    patch_fallback: np.ndarray | None = None

    def field(self, k: int) -> np.ndarray:
        """The dense displacement field of frame ``k`` (:func:`ecc_jax.patch_field`).

        Args:
            k: the frame index.

        Returns:
            (h, w, 2) float64 ``(dx, dy)``: reference pixel (x, y) -> frame (x + dx, y + dy).

        Examples:
            >>> from ecc_jax.synthetic import nonrigid_stack
            >>> frames, true = nonrigid_stack(3, 64)
            >>> res = ej.align_stack(frames, patches=(2, 2), batch_size=3, progress=False)
            >>> error = np.linalg.norm(res.field(2) - true[2], axis=-1)[16:-16, 16:-16]
            >>> bool(error.mean() < 0.5)  # px
            True
        """
        shape, centres = _geometry(self.settings)
        return np.asarray(patch_field(self.warps[k], self.patch_warps[k], centres, shape))


def _geometry(settings: dict):
    """((h, w), centres (gy, gx, 2)) of a run's patch grid."""
    p = settings["patches"]
    shape = tuple(p["shape"])
    from ..patches import patch_centres_of

    return shape, patch_centres_of(*patch_boxes(shape, p["grid"], p["overlap"]))


# ----------------------------------------------------------------------------- the run
class PatchRun(Run):
    """:class:`~ecc_jax.stack.chunks.Run` with :func:`ecc_jax.align_patches` for every frame."""

    def __init__(self, patches, *args):
        self.patches = check_patches(patches)
        super().__init__(*args)
        self.static = self._static()

    def _settings(self, motion, reference, init, options: dict) -> dict:
        settings = super()._settings(motion, reference, init, options)
        return {**settings, "patches": {**self.patches, "shape": list(self.grid)}}

    def _static(self) -> tuple:
        starts, size = patch_boxes(self.grid, self.patches["grid"], self.patches["overlap"])
        options = dict(self.options)
        global_motion = options.pop("motion")
        search = options.pop("init", None) == SEARCH
        patch_options = {**PATCH_ALIGN_DEFAULTS, **options}
        return (
            ("starts", starts),
            ("size", size),
            ("motion", self.patches["motion"]),
            ("global_motion", global_motion),
            ("search", search),
            ("options", tuple(sorted(options.items()))),
            ("patch_options", tuple(sorted(patch_options.items()))),
        )

    def _dispatch(self, frames: np.ndarray):
        min_rho = self.patches["min_rho"]
        return _patches_sharded(
            *self._inputs(frames), min_rho, mesh=self.mesh.mesh, static=self.static
        )

    def _rows(self, arrays: list[np.ndarray]) -> PatchStackAlignment:
        rigid = super()._rows(arrays)
        warps, rho, status, fallback = arrays[5:]
        return PatchStackAlignment(
            **table_fields(rigid),
            patch_warps=warps.astype(np.float64),
            patch_rho=rho.astype(np.float64),
            patch_status=status.astype(np.int32),
            patch_fallback=fallback.astype(bool),
        )


@partial(jax.jit, static_argnames=("mesh", "static"))
def _patches_sharded(template, frames, inits, masks, min_rho, *, mesh, static: tuple):
    """:func:`ecc_jax.align_patches` of each frame (rows split over ``mesh``): the global warp,
    rho, status, iterations and corner_std, then the patch warps, rho, status and fallback."""
    static = dict(static)
    static["options"], static["patch_options"] = (
        dict(static["options"]),
        dict(static["patch_options"]),
    )

    def one(frame, init):
        res = patches_core(
            as_image(template, "reference"),
            as_image(frame, "frame"),
            init,
            min_rho,
            masks.get("template_mask"),
            masks.get("image_mask"),
            **static,
        )
        g = res.global_
        corner_std = jnp.full(4, jnp.nan, g.rho.dtype) if g.corner_std is None else g.corner_std
        rigid = (g.warp, g.rho, g.status, g.iterations, corner_std)  # as align_sharded's rows
        return *rigid, res.warps, res.rho, res.status, res.fallback

    def per_device(frames, inits):
        if jax.default_backend() == "cpu":  # one frame at a time: its patches vmapped
            return jax.lax.map(lambda x: one(*x), (frames, inits))
        return jax.vmap(one)(frames, inits)

    rows = P(AXIS)
    return jax.shard_map(
        per_device, mesh=mesh, in_specs=(rows, rows), out_specs=rows, check_vma=False
    )(frames, inits)


# ----------------------------------------------------------------------------- the tables
class PatchTables(SideTables):
    """The stack CSV and the patch CSV beside it (:class:`~.side.SideTables`)."""

    tag = PATCH_TAG
    suffix = ".patches.csv"
    holds = "the patch warps"
    fields = ("patch_warps", "patch_rho", "patch_status", "patch_fallback")
    result_type = PatchStackAlignment

    def _entries(self) -> int:
        return 9 if self.settings["patches"]["motion"] == "homography" else 6

    def columns(self) -> list[str]:
        gy, gx = self.settings["patches"]["grid"]
        names = [f"m{r}{c}" for r in range(3) for c in range(3)][: self._entries()]
        columns = ["frame"]
        for i in range(gy):
            for j in range(gx):
                columns += [f"p{i}{j}_{n}" for n in (*names, "rho", "status", "fallback")]
        return columns

    def format_rows(self, part: dict, first: int) -> str:
        entries = self._entries()
        out = io.StringIO()
        writer = csv.writer(out, lineterminator="\n")
        for k in range(len(part["patch_rho"])):
            row = [first + k]
            for w, r, s, f in zip(
                part["patch_warps"][k].reshape(-1, 9),
                part["patch_rho"][k].ravel(),
                part["patch_status"][k].ravel(),
                part["patch_fallback"][k].ravel(),
                strict=True,
            ):
                row += [*(repr(float(v)) for v in w[:entries]), repr(float(r))]
                row += [Status.describe(s), int(f)]
            writer.writerow(row)
        return out.getvalue()

    def parse(self, rows: list[list[str]]) -> dict:
        gy, gx = self.settings["patches"]["grid"]
        entries = self._entries()
        n, per = len(rows), entries + 3
        table = np.array(rows, dtype=object).reshape(n, gy * gx, per)
        warps = np.tile(np.eye(3), (n, gy * gx, 1, 1))
        warps.reshape(n, gy * gx, 9)[..., :entries] = table[..., :entries].astype(float)
        status = np.vectorize(lambda s: Status[s].value, otypes=[np.int32])(table[..., -2])
        return {
            "patch_warps": warps.reshape(n, gy, gx, 3, 3),
            "patch_rho": table[..., -3].astype(float).reshape(n, gy, gx),
            "patch_status": status.reshape(n, gy, gx),
            "patch_fallback": table[..., -1].astype(int).astype(bool).reshape(n, gy, gx),
        }

    def empty(self) -> dict:
        gy, gx = self.settings["patches"]["grid"]
        return {
            "patch_warps": np.zeros((0, gy, gx, 3, 3)),
            "patch_rho": np.zeros((0, gy, gx)),
            "patch_status": np.zeros((0, gy, gx), np.int32),
            "patch_fallback": np.zeros((0, gy, gx), bool),
        }


# ----------------------------------------------------------------------------- warping
def warp_patch_stack(stack, res: PatchStackAlignment, interpolation: str, fill, batch_size: int):
    """:func:`ecc_jax.warp_stack` of a patch run: each frame sampled at (x, y) + its field."""
    shape, centres = _geometry(res.settings)
    dtype = float_dtype(stack.dtype)

    def one(frame, global_warp, patch_warps):
        field = patch_field(global_warp, patch_warps, centres, shape)
        return warp_field(frame, field, interpolation=interpolation, fill=fill)

    warp_chunk = jax.jit(jax.vmap(one))  # compiled once per call (and chunk length)
    for i, j in stack.chunks(0, batch_size):
        frames = jnp.asarray(stack.read(i, j), dtype)
        G = jnp.asarray(res.warps[i:j], dtype)
        yield np.asarray(warp_chunk(frames, G, jnp.asarray(res.patch_warps[i:j], dtype)))
