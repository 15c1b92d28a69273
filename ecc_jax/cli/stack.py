"""``ecc-jax stack INPUT --out DIR|FILE.tif|FILE.mp4``: align a stack, write it and its CSV.

Opens INPUT (:func:`ecc_jax.io.open_stack`), aligns every frame to the reference
(:func:`ecc_jax.align_stack`, resuming from an existing CSV of the same settings), writes
the aligned stack (:func:`ecc_jax.io.write_stack`) and judges every frame by the success
rule (:func:`.rule.verdict`): a frame that fails is listed with the reason and kept.

The aligned stack is written only once the CSV is complete, from the CSV's warps, under a
temporary name renamed when done: a run killed at any point and started again resumes the
CSV and then writes a complete file.
"""

from __future__ import annotations

import argparse
import collections
import itertools
import os
import types

import jax
import numpy as np

import ecc_jax as ej

from .. import io
from ..align import DEFAULTS
from ..stack.chunks import ON_FAILURE
from ..stack.freeform import FreeformTables
from ..stack.patches import PatchTables
from .errors import CliError
from .files import read_image
from .options import add_alignment_options, library_options
from .rule import SUCCESS_RULE, verdict


def add_parser(commands) -> None:
    """The ``stack`` command's options."""
    p = commands.add_parser(
        "stack",
        help="align every frame of a stack to a reference",
        description="Align every frame of INPUT (a folder of images in sorted name order, a "
        "multi-page TIFF, a video file or a .npy stack) to a reference, chunk by chunk over "
        "every JAX device, and write the aligned stack and a CSV of per-frame warps (OpenCV's "
        "warpMatrix, row-major: reference (x, y, 1) -> frame coordinates), rho, status "
        "and iterations. The CSV is written chunk by chunk: run the same command again to "
        "resume an interrupted run.",
        epilog=SUCCESS_RULE + "Exit codes: 0 every frame aligned; 1 some frames failed the "
        "rule: they are listed with the reason and kept in the outputs (a failed status "
        "NONFINITE, DEGENERATE or NO_OVERLAP with the --on-failure warp, a rule failure with "
        "its own warp; the CSV holds every status); 2 usage errors, unreadable input, frames "
        "of differing shapes, or a CSV from other settings.",
    )
    _add_files(p)
    _add_run_options(p)
    _add_non_rigid_options(p)
    add_alignment_options(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=run_stack)


def _add_files(p) -> None:
    """INPUT and what is written: --out, --fps, --side-by-side, --grey."""
    p.add_argument(
        "input",
        metavar="INPUT",
        help=f"folder of images, multi-page TIFF, video ({', '.join(io.VIDEO_SUFFIXES)}) or .npy",
    )
    p.add_argument(
        "--out",
        required=True,
        metavar="DIR|FILE.tif|FILE.mp4",
        help="aligned stack: a .tif/.tiff file (multi-page), a video file "
        f"({', '.join(io.VIDEO_SUFFIXES)}; 8-bit) or a folder of frames",
    )
    p.add_argument(
        "--fps",
        type=float,
        metavar="F",
        help=f"frame rate of a video --out (default: INPUT's, if a video, else {io.DEFAULT_FPS:g})",
    )
    p.add_argument(
        "--side-by-side",
        action="store_true",
        help="write each input frame beside its aligned frame (before | after)",
    )
    p.add_argument("--grey", action="store_true", help="read a video INPUT's luma plane only")


def _add_run_options(p) -> None:
    """The run: --reference, its resumable --csv, --on-failure, tracking, --batch-size."""
    p.add_argument(
        "--reference",
        default="first",
        metavar="REF",
        help="first (frame 0), mean (running mean of the aligned frames), a frame index, "
        "or an image file (default: %(default)s)",
    )
    p.add_argument(
        "--csv",
        metavar="PATH",
        help="per-frame table (default: FILE.csv beside FILE.tif, or DIR/warps.csv)",
    )
    p.add_argument(
        "--overwrite", action="store_true", help="start over instead of resuming from --csv"
    )
    p.add_argument(
        "--on-failure",
        choices=list(ON_FAILURE),
        default="last",
        help="warp of a failed frame: the last good one, or the identity (default: %(default)s)",
    )
    p.add_argument(
        "--no-track",
        action="store_true",
        help="start every frame from the identity, not from the last good warp",
    )
    p.add_argument(
        "--batch-size",
        type=int,
        default=64,
        metavar="B",
        help="frames per chunk (default: %(default)s)",
    )


def _add_non_rigid_options(p) -> None:
    """Non-rigid alignment: by patches after the global one (--patches, --patch-motion), or
    by a B-spline field (--freeform)."""
    p.add_argument(
        "--patches",
        metavar="GYxGX",
        help="non-rigid: after the global alignment (--motion), align a GY x GX grid of "
        "overlapping patches per frame and warp each frame by the smooth field they give; "
        "the patch warps go to CSV_STEM.patches.csv beside the CSV",
    )
    p.add_argument(
        "--patch-motion",
        choices=list(ej.MOTIONS),
        default="translation",
        help="each patch's warp model, with --patches (default: %(default)s)",
    )
    p.add_argument(
        "--freeform",
        metavar="GYxGX",
        help="non-rigid: align each frame by a cubic B-spline field of GY x GX cells "
        "(no global alignment; --motion affine, no --method; --max-iters, --tol, --levels "
        "and --blur-sigma are the B-spline's) and warp it by that field; the CSV holds each "
        "field's affine fit, the control displacements go to CSV_STEM.freeform.csv",
    )


def run_stack(args: argparse.Namespace) -> int:
    """The ``stack`` command: align every frame, write the aligned stack and the CSV."""
    csv_path = args.csv or _default_csv(args.out)
    reference = _stack_reference(args.reference)
    if os.path.realpath(args.input) == os.path.realpath(args.out):
        raise CliError(f"--out {args.out!r} is INPUT: choose another folder")
    non_rigid = _non_rigid_option(args)
    try:
        frames = io.open_stack(args.input, grey=args.grey)
        if args.overwrite:
            sides = (PatchTables.path_of(csv_path), FreeformTables.path_of(csv_path))
            for path in (csv_path, *sides):
                if os.path.exists(path):
                    os.remove(path)
        if os.path.exists(csv_path):
            print(f"resuming from {csv_path}")
        if not args.out.lower().endswith(io.TIFF_SUFFIXES + io.VIDEO_SUFFIXES):
            os.makedirs(args.out, exist_ok=True)
        res = ej.align_stack(
            frames,
            reference,
            motion=args.motion,
            batch_size=args.batch_size,
            track=not args.no_track,
            on_failure=args.on_failure,
            out=csv_path,
            progress=not args.no_progress,
            **non_rigid,
        )
        shape = reference.shape[:2] if isinstance(reference, np.ndarray) else None
        fps = args.fps or getattr(frames, "fps", None)
        aligned = _output_frames(frames, res, shape, args)
        if jax.process_index() == 0:  # under jax.distributed, one process writes
            io.write_stack(args.out, aligned, frames.dtype, len(res), fps)
        else:
            collections.deque(aligned, maxlen=0)  # the others take part in the warps
    except (TypeError, ValueError, OSError) as err:
        raise CliError(str(err)) from None
    grid = frames.shape[1:3] if shape is None else shape
    reasons = {k: why for k, (ok, why) in enumerate(frame_verdicts(res, grid)) if not ok}
    print(stack_summary(res, reasons, args.out, csv_path))
    if reasons:
        raise CliError(f"{len(reasons)} of {len(res)} frames failed", code=1)
    return 0


def _output_frames(frames, res, shape, args):
    """The chunks to write: the aligned frames, or with ``--side-by-side`` each input frame
    beside its aligned frame (the shorter one padded with zeros below)."""
    options = dict(interpolation=args.interpolation, batch_size=args.batch_size)
    aligned = ej.warp_stack(frames, res, shape, **options)  # by the fields of a non-rigid run
    if not args.side_by_side:
        yield from aligned
        return
    for i, after in zip(range(0, len(res), args.batch_size), aligned, strict=True):
        before = np.asarray(frames[i : i + args.batch_size])
        yield _beside(before.astype(after.dtype), after)


def _beside(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Two chunks (b, h, w[, C]) side by side, the shorter one padded with zeros below."""
    height = max(left.shape[1], right.shape[1])

    def padded(x):
        return np.pad(x, [(0, 0), (0, height - x.shape[1])] + [(0, 0)] * (x.ndim - 2))

    return np.concatenate([padded(left), padded(right)], axis=2)


def frame_verdicts(res, template_shape):
    """``(ok, reason)`` of :func:`.rule.verdict` for each frame of ``res``, in order.

    Args:
        res: the :class:`ecc_jax.StackAlignment` of the run (its ``settings["frame_shape"]``
            gives each frame's (H, W)).
        template_shape: (h, w) of the reference grid, in pixels.

    The start warp the rule measures area and stretch from is the identity.
    """
    frame_shape = tuple(res.settings["frame_shape"][:2])
    for k in range(len(res)):
        frame = types.SimpleNamespace(
            status=res.status[k], rho=res.rho[k], iterations=res.iterations[k], warp=res.warps[k]
        )
        yield verdict(frame, template_shape, frame_shape)


def _non_rigid_option(args) -> dict:
    """align_stack's align options and ``patches=`` (from --patches GYxGX and
    --patch-motion) or ``freeform=`` (from --freeform GYxGX and the numeric options)."""
    rigid = {"method": args.method, "interpolation": args.interpolation}
    if args.patches is not None and args.freeform is not None:
        raise CliError("--patches and --freeform are two non-rigid models: give one")
    if args.patches is not None:
        patches = {"grid": _grid(args.patches, "--patches"), "motion": args.patch_motion}
        return {**rigid, "patches": patches, **library_options(args)}
    if args.freeform is None:
        return {**rigid, **library_options(args)}
    if args.method != DEFAULTS["method"]:
        raise CliError("--method does not apply with --freeform (the B-spline's own step)")
    return {"freeform": {"grid": _grid(args.freeform, "--freeform"), **library_options(args)}}


def _grid(text: str, flag: str) -> tuple[int, int]:
    """A grid GYxGX of integers >= 1 (CliError naming ``flag`` otherwise)."""
    try:
        grid = tuple(int(v) for v in text.lower().split("x"))
    except ValueError:
        grid = ()
    if len(grid) != 2 or min(grid) < 1:
        raise CliError(f"{flag} must look like 4x4, got {text!r}")
    return grid


def _default_csv(out: str) -> str:
    """FILE.csv beside FILE.tif or FILE.mp4, or DIR/warps.csv."""
    if out.lower().endswith(io.TIFF_SUFFIXES + io.VIDEO_SUFFIXES):
        return os.path.splitext(out)[0] + ".csv"
    return os.path.join(out, "warps.csv")


def _stack_reference(text: str):
    """--reference: first -> 0, mean, an integer index, or an image file."""
    if text == "first":
        return 0
    if text == "mean":
        return text
    try:
        return int(text)
    except ValueError:
        return read_image(text)


def stack_summary(res, reasons: dict, out: str, csv_path: str) -> str:
    """The command's report, as printed: frames per status, how many failed the success
    rule, and (the first 20 of) the failed frames with the reason.

    Args:
        res: the :class:`ecc_jax.StackAlignment` of the run.
        reasons: frame index -> why it failed the rule, for the failed frames only.
        out: the aligned stack's path, as given.
        csv_path: the table's path, as given.
    """
    counts = np.bincount(res.status, minlength=len(ej.Status))
    statuses = ", ".join(f"{counts[s]} {s.name}" for s in ej.Status if counts[s])
    lines = [f"{len(res)} frames -> {out}: {statuses}; {len(reasons)} failed; table {csv_path}"]
    if reasons:
        fallback = f"; kept with the {res.settings['on_failure']} warp"
        lines.append("failed frames (kept in the outputs):")
        for k, reason in itertools.islice(reasons.items(), 20):
            kept = "" if ej.Status.ok(res.status[k]) else fallback
            lines.append(f"  {k}: {reason}{kept}")
        if len(reasons) > 20:
            lines.append(f"  ... and {len(reasons) - 20} more (see the table)")
    return "\n".join(lines)
