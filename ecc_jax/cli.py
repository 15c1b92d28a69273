"""The ``ecc-jax`` command line.

Commands::

    ecc-jax --version
    ecc-jax demo [--out demo.png] [--seed N]
        Align a known affine warp of ``skimage.data.camera()`` (with a gain/bias change
        and noise), print the true and recovered warps, and write a 5-panel picture:
        template | image | aligned | |difference| before | |difference| after, each
        difference taken after the least-squares gain and bias fit of that panel's image
        to the template (so re-lighting is not shown as residual).
    ecc-jax align TEMPLATE IMAGE [--motion M] [--method X] [--init search|JSON|warp.json]
                  [--template-mask FILE] [--image-mask FILE] [--out aligned.png]
                  [--warp-out warp.json] [--max-iters N] [--tol T] [--levels L|auto]
                  [--blur-sigma S|auto] [--interpolation linear|cubic]
        Align IMAGE to TEMPLATE (PNG, JPEG, TIFF; 8/16-bit or float; grey or colour),
        print a one-line summary, and optionally write the aligned image (IMAGE's dtype,
        TEMPLATE's size, 0 where the warp leaves IMAGE; not written when the alignment
        fails) and the warp as JSON. Without ``--init``, a template smaller than the image
        (in either dimension) is first found by a global translation search
        (``init="search"``); otherwise the start is the identity. Masks are image files
        of the template's / image's size: non-zero pixels are used.
    ecc-jax stack INPUT --out DIR|FILE.tif [--reference first|mean|INDEX|PATH] [--motion M]
                  [--method X] [--batch-size B] [--levels L|auto] [--max-iters N]
                  [--on-failure last|identity] [--no-track] [--csv PATH] [--overwrite]
        Align every frame of a folder of images (sorted by name), a multi-page TIFF or a
        .npy stack to a reference (:func:`ecc_jax.align_stack`), write the aligned stack
        (a multi-page TIFF, or a folder of frame_NNNNNN.png/.tif) and the per-frame CSV of
        warps, rho, status and iterations; an existing CSV with the same settings is
        resumed. A frame that fails the success rule is listed with the reason and kept
        (a failed status with the fallback warp, a rule failure with its own warp).
    ecc-jax paper [--trials N] [--sigma-p S ...] [--methods M ...] [--out DIR]
                  [--image PATH] [--j-max J] [--j-cumulative J] [--seed K]
                  [--experiments noise photometric cumulative] [--quick] [--no-progress]
        The paper's simulations (Sec. IV, Figs. 1-3: MSD, PoC, cumulative PoC of
        FA-ECC, IC-ECC, FA-LK and SIC; ``skimage.data.camera()`` stands in for the
        unavailable "Takeo" image): figures as PNG, the numbers as results.json and CSV
        (:mod:`ecc_jax.paper`).

Options not given (``--max-iters``, ``--tol``, ``--levels``, ``--blur-sigma``) take the
library's defaults (:func:`ecc_jax.align`).

Warps follow the library's convention: a 3x3 matrix mapping template (x, y, 1) to image
coordinates (OpenCV's ``warpMatrix``). A warp JSON file is ``{"warp": 3x3 list, "motion",
"method", "rho", "status", "iterations"}``; ``--init`` also accepts a bare 3x3 or 2x3 list,
in a file or inline (``--init '[[1, 0, 118], [0, 1, 103]]'``).

The success rule (:func:`verdict`; the same for ``align``, ``demo`` and every frame of
``stack``). An alignment succeeds when

* its status is CONVERGED, or MAX_ITERS with rho >= ``RHO_MIN`` = 0.5 (below it, the
  aligned image, after the best gain and bias, explains less than a quarter of the
  template's variance); NONFINITE, DEGENERATE and NO_OVERLAP fail; and
* its warp is plausible: the template centre maps inside the image, and the warp's local
  affine part there (the Jacobian of the homography), relative to the start warp's,
  changes the area by a factor within [1/4, 4] (``MAX_AREA_CHANGE``) and stretches no
  direction more than 4 times another (``MAX_STRETCH``).

The thresholds come from measurements (affine fa-ecc, 50 iterations, 95 pairs from
``skimage.data``: camera, moon, astronaut's channels against each other, textures, with
noise of up to 4.6 times the image's standard deviation; 200 px crops of the 512 px camera
with and without the search; shifts beyond the capture range; unrelated images). The 46
correct alignments (corner error < 1 px; 13 of them MAX_ITERS) had rho >= 0.53, area
changes 0.99-1.01 and stretch <= 1.05: the rule fails none of them. Of the 35 gross
failures (33 MAX_ITERS, rho -0.08 to 0.79, area changes 0.08 to 1231) it fails 22; the 13
it passes had rho 0.51-0.79, area changes 0.50-3.0 and stretch <= 3.8 (shifts of 20-90 px
between same-size images, and crops not searched). So a MAX_ITERS that passes is not proven
right: the rule rejects what rho or the warp's shape shows to be wrong, and is loose on
purpose, since a failure exits 1 and writes no aligned image. Near misses (1-4 px under
extreme noise) fail on rho in 6 of 14.

Compiled code is cached in ``~/.cache/ecc_jax`` (set ``ECC_JAX_NO_CACHE=1`` to disable).

Exit codes: 0 success; 1 an alignment failed the success rule (for ``stack``: any frame;
the outputs are still written), with the reason on stderr; 2 usage errors, unreadable or
unwritable files, bad JSON, masks of the wrong size.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import types

import numpy as np

import ecc_jax as ej

from . import paper, stack

__all__ = ["main"]

OK_STATUSES = (ej.Status.CONVERGED, ej.Status.MAX_ITERS)
RHO_MIN = 0.5  # MAX_ITERS below this fails the success rule (see the module docstring)
MAX_AREA_CHANGE = 4.0  # a plausible warp changes the template's area by at most 4x either way
MAX_STRETCH = 4.0  # ... and stretches no direction more than 4x another
STATUS_REASONS = {
    ej.Status.NONFINITE: "a NaN or infinity appeared (status NONFINITE): check the images and "
    "the initial warp",
    ej.Status.DEGENERATE: "no well-defined update (status DEGENERATE): the template or the "
    "warped image is flat, or its texture cannot fix the motion",
    ej.Status.NO_OVERLAP: "the warped template left the image (status NO_OVERLAP)",
}
SUCCESS_RULE = (
    f"An alignment succeeds when its status is CONVERGED, or MAX_ITERS with rho >= {RHO_MIN}, "
    "and its warp is plausible: the template centre maps inside the image, and, relative to "
    f"the start warp, the area changes by at most {MAX_AREA_CHANGE:g}x either way and no "
    f"direction is stretched more than {MAX_STRETCH:g}x another. "
)
ALIGN_HINT = "If the images do match, try --init search, a closer --init, or --levels."
DIFF_WHITE = 2.0  # demo: a |difference| of 2 template standard deviations is white
GREY_WEIGHTS = np.array([0.2125, 0.7154, 0.0721])  # ITU-R BT.709, as skimage.color.rgb2gray
PANEL_GAP = 4  # px of white between montage panels
LABEL_HEIGHT = 16  # px of the label band above the panels
DEMO_SIZE = 192  # template side (px) of the demo
TIFF_SUFFIXES = (".tif", ".tiff")  # ecc-jax stack --out FILE.tif: one multi-page TIFF


class CliError(Exception):
    """A user-facing error: ``message`` goes to stderr, ``code`` is the exit status."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code


# ----------------------------------------------------------------------------- entry point
def main(argv: list[str] | None = None) -> int:
    """Run ``ecc-jax`` with ``argv`` (default ``sys.argv[1:]``); return the exit code."""
    parser = _build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:  # --help, --version and usage errors
        return 0 if exit_.code is None else int(exit_.code)
    _enable_compilation_cache()
    try:
        return args.run(args)
    except CliError as err:
        print(f"ecc-jax {args.command}: error: {err}", file=sys.stderr)
        return err.code


def _enable_compilation_cache() -> None:
    """Keep compiled alignments on disk so repeated commands skip most compile time.

    Uses ``$XDG_CACHE_HOME/ecc_jax`` (``~/.cache/ecc_jax``) unless JAX's own
    ``jax_compilation_cache_dir`` is already set or ``ECC_JAX_NO_CACHE`` is.
    """
    import jax

    if os.environ.get("ECC_JAX_NO_CACHE") or jax.config.jax_compilation_cache_dir:
        return
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    jax.config.update("jax_compilation_cache_dir", os.path.join(root, "ecc_jax"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ecc-jax",
        description="Image alignment by ECC maximization (Evangelidis & Psarakis 2008).",
        epilog="Exit codes: 0 success, 1 failed alignment, 2 usage or file errors.",
    )
    parser.add_argument("--version", action="version", version=f"ecc-jax {ej.__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    demo = commands.add_parser("demo", help="align a built-in example and write a picture")
    demo.add_argument("--out", default="demo.png", help="output PNG (default: %(default)s)")
    demo.add_argument("--seed", type=int, default=0, help="noise seed (default: %(default)s)")
    demo.set_defaults(run=run_demo)

    _add_align_parser(commands)
    _add_stack_parser(commands)
    _add_paper_parser(commands)
    return parser


def _add_align_parser(commands) -> None:
    """The ``align`` command's options."""
    p = commands.add_parser(
        "align",
        help="align IMAGE to TEMPLATE",
        description="Align IMAGE to TEMPLATE (PNG, JPEG or TIFF; grey or colour). The warp maps "
        "template (x, y, 1) to image coordinates (OpenCV's warpMatrix).",
        epilog=SUCCESS_RULE + "Exit codes: 0 success; 1 the alignment failed (the reason is "
        "printed; the aligned image is not written); 2 usage errors, unreadable files, bad "
        "JSON, masks of the wrong size.",
    )
    p.add_argument("template", metavar="TEMPLATE", help="template (reference) image file")
    p.add_argument("image", metavar="IMAGE", help="image file to align to the template")
    p.add_argument(
        "--init",
        metavar="WARP",
        help="initial warp: 'search' (global translation search, then ECC), inline JSON "
        "('[[1, 0, 118], [0, 1, 103]]', 2x3 or 3x3, or {\"warp\": ...}) or a JSON file "
        "(e.g. a --warp-out). Default: 'search' when the template is smaller than the image "
        "in either dimension, else the identity",
    )
    p.add_argument(
        "--template-mask", metavar="FILE", help="image of TEMPLATE's size: non-zero = used"
    )
    p.add_argument("--image-mask", metavar="FILE", help="image of IMAGE's size: non-zero = valid")
    p.add_argument("--out", metavar="FILE", help="write the aligned image (IMAGE's dtype)")
    p.add_argument("--warp-out", metavar="JSON", help="write the warp and status as JSON")
    _add_alignment_options(p)
    p.set_defaults(run=run_align)


def _add_alignment_options(p) -> None:
    """--motion, --method, --max-iters, --tol, --levels, --blur-sigma, --interpolation.

    The numeric options default to None: only those given are passed on, so the library's
    own defaults apply to the others.
    """
    p.add_argument(
        "--motion",
        choices=list(ej.MOTIONS),
        default="affine",
        help="warp model (default: %(default)s)",
    )
    p.add_argument(
        "--method",
        choices=list(ej.METHODS),
        default="fa-ecc",
        help="algorithm (default: %(default)s)",
    )
    library = "(default: the library's, see README)"
    p.add_argument("--max-iters", type=int, metavar="N", help=f"iteration budget {library}")
    p.add_argument(
        "--tol", type=float, metavar="T", help=f"stop when the update is below T {library}"
    )
    p.add_argument(
        "--levels",
        type=_number_or_auto(int),
        metavar="L",
        help=f"pyramid levels, an integer or 'auto' {library}",
    )
    p.add_argument(
        "--blur-sigma",
        type=_number_or_auto(float),
        metavar="S",
        help=f"Gaussian prefilter in px, a number or 'auto' {library}",
    )
    p.add_argument(
        "--interpolation",
        choices=["linear", "cubic"],
        default="linear",
        help="sampling kernel (default: %(default)s)",
    )


def _number_or_auto(kind):
    """An argparse ``type``: ``"auto"`` as it is, anything else converted by ``kind``."""

    def parse(text: str):
        if text == "auto":
            return text
        try:
            return kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected {'an integer' if kind is int else 'a number'} or 'auto', got {text!r}"
            ) from None

    return parse


def _library_options(args: argparse.Namespace) -> dict:
    """The numeric alignment options the user gave (the others keep the library's defaults)."""
    names = ("max_iters", "tol", "levels", "blur_sigma")
    return {name: getattr(args, name) for name in names if getattr(args, name) is not None}


def _add_stack_parser(commands) -> None:
    """The ``stack`` command's options."""
    p = commands.add_parser(
        "stack",
        help="align every frame of a stack to a reference",
        description="Align every frame of INPUT (a folder of images in sorted name order, a "
        "multi-page TIFF or a .npy stack) to a reference, chunk by chunk over every JAX "
        "device, and write the aligned stack and a CSV of per-frame warps (OpenCV's "
        "warpMatrix, row-major: reference (x, y, 1) -> frame coordinates), rho, status "
        "and iterations. The CSV is written chunk by chunk: run the same command again to "
        "resume an interrupted run.",
        epilog=SUCCESS_RULE + "Exit codes: 0 every frame aligned; 1 some frames failed the "
        "rule: they are listed with the reason and kept in the outputs (a failed status "
        "NONFINITE, DEGENERATE or NO_OVERLAP with the --on-failure warp, a rule failure with "
        "its own warp; the CSV holds every status); 2 usage errors, unreadable input, frames "
        "of differing shapes, or a CSV from other settings.",
    )
    p.add_argument("input", metavar="INPUT", help="folder of images, multi-page TIFF or .npy")
    p.add_argument(
        "--out",
        required=True,
        metavar="DIR|FILE.tif",
        help="aligned stack: a .tif/.tiff file (multi-page) or a folder of frames",
    )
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
        choices=list(stack.ON_FAILURE),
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
    _add_alignment_options(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=run_stack)


def _add_paper_parser(commands) -> None:
    """The ``paper`` command's options (the runner is :mod:`ecc_jax.paper`)."""
    p = commands.add_parser(
        "paper",
        help="run the paper's simulations (Sec. IV) and draw Figs. 1-3",
        description="The Monte-Carlo experiments of Sec. IV of Evangelidis & Psarakis (2008): "
        "Fig. 1 (noise), Fig. 2 (photometric distortion), Fig. 3 (cumulative PoC), affine "
        "warps, sigma_i = 8. The paper's 'Takeo' image is not available: skimage.data.camera() "
        "stands in for it unless --image is given. Writes PNG figures, results.json, poc.csv "
        "and msd.csv into --out.",
    )
    p.add_argument("--trials", type=int, metavar="N", help="realisations per sigma_p (5000)")
    p.add_argument(
        "--sigma-p",
        type=float,
        nargs="+",
        metavar="S",
        help="point perturbations, px (2 4 6 8 10 12); 2, 6, 10 (if listed) get MSD panels",
    )
    p.add_argument(
        "--methods",
        nargs="+",
        choices=list(ej.METHODS),
        default=list(paper.DEFAULT_METHODS),
        metavar="M",
        help=f"of {', '.join(ej.METHODS)} (default: {' '.join(paper.DEFAULT_METHODS)})",
    )
    p.add_argument(
        "--experiments",
        nargs="+",
        choices=list(paper.EXPERIMENTS),
        default=list(paper.EXPERIMENTS),
        metavar="E",
        help="of noise (Fig. 1), photometric (Fig. 2), cumulative (Fig. 3) (default: all)",
    )
    p.add_argument(
        "--out", default="paper_results", metavar="DIR", help="output folder (default: %(default)s)"
    )
    p.add_argument("--image", metavar="PATH", help="grey image (0..255) instead of camera()")
    p.add_argument("--j-max", type=int, metavar="J", help="iterations of Figs. 1, 2 (15)")
    p.add_argument("--j-cumulative", type=int, metavar="J", help="j_MAX of Fig. 3 (100)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed (default: %(default)s)")
    p.add_argument(
        "--quick",
        action="store_true",
        help="a small run: 40 trials, sigma_p 2 6 10, j_MAX 30 (explicit options win)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=lambda args: paper.run_command(args))


# ----------------------------------------------------------------------------- success rule
def verdict(result, template_shape, image_shape, init=None) -> tuple[bool, str]:
    """The CLI's success rule (module docstring): whether an alignment succeeded, and why not.

    Args:
        result: anything with ``status`` (an :class:`ecc_jax.Status` code), ``rho``,
            ``iterations`` and ``warp`` (3, 3): an :class:`ecc_jax.Alignment`, or one frame
            of an :class:`ecc_jax.StackAlignment`.
        template_shape, image_shape: (H, W) of the template and of the image, in pixels.
        init: the start warp (3, 3), or None for the identity (also for ``"search"``: a
            translation); the warp's change of area and stretch is measured from it.

    Returns:
        ``(ok, reason)``: reason is ``""`` for a success, else a sentence saying why it failed.
    """
    status = ej.Status(int(result.status))
    if status not in OK_STATUSES:
        return False, STATUS_REASONS[status]
    rho = float(result.rho)
    if status == ej.Status.CONVERGED:
        stopped = "converged"
    else:
        stopped = f"did not converge in {int(result.iterations)} iterations"
        if not rho >= RHO_MIN:
            return False, f"{stopped} and rho {rho:.3g} < {RHO_MIN}: the images may not overlap"
    problem = implausible(result.warp, template_shape, image_shape, init)
    return (False, f"{stopped} (rho {rho:.3g}) but {problem}") if problem else (True, "")


def implausible(warp, template_shape, image_shape, init=None) -> str:
    """Why ``warp`` (3, 3, template -> image) is not a plausible alignment, or ``""``.

    Measured at the template centre: it must map inside the (H, W) image, and the local
    affine part there, relative to that of ``init`` (None: the identity), may change the
    area by at most ``MAX_AREA_CHANGE`` either way and stretch one direction at most
    ``MAX_STRETCH`` times more than another (the ratio of its singular values).
    """
    h, w = template_shape
    centre = np.array([(w - 1) / 2, (h - 1) / 2])
    point, jacobian = _local_affine(np.asarray(warp, np.float64), centre)
    if point is None:
        return "the warp sends the template centre to infinity"
    height, width = image_shape
    if not (0 <= point[0] <= width - 1 and 0 <= point[1] <= height - 1):
        return (
            f"the warp maps the template centre to ({point[0]:.1f}, {point[1]:.1f}), outside "
            f"the {width}x{height} image"
        )
    start = None if init is None else _local_affine(np.asarray(init, np.float64), centre)[1]
    if start is not None:  # invertible: det J = det(W) / q_z^3 for a finite point
        jacobian = jacobian @ np.linalg.inv(start)
    area = abs(np.linalg.det(jacobian))
    if not 1 / MAX_AREA_CHANGE <= area <= MAX_AREA_CHANGE:
        return (
            f"the warp changes the template's area by a factor of {area:.3g} (a plausible "
            f"one: 1/{MAX_AREA_CHANGE:g} to {MAX_AREA_CHANGE:g})"
        )
    big, small = np.linalg.svd(jacobian, compute_uv=False)
    if not big <= MAX_STRETCH * small:
        return (
            f"the warp stretches one direction {big / max(small, 1e-300):.3g} times more than "
            f"another (a plausible one: at most {MAX_STRETCH:g})"
        )
    return ""


def _local_affine(warp: np.ndarray, point: np.ndarray):
    """``(W(point), J)``: where the 3x3 ``warp`` maps the (x, y) ``point`` and its 2x2
    Jacobian there; ``(None, None)`` where a homography sends it to infinity or behind."""
    q = warp @ np.append(point, 1.0)
    if not q[2] > 0:
        return None, None
    mapped = q[:2] / q[2]
    return mapped, (warp[:2, :2] - np.outer(mapped, warp[2, :2])) / q[2]


# ----------------------------------------------------------------------------- align
def run_align(args: argparse.Namespace) -> int:
    """The ``align`` command: read, align, judge by :func:`verdict`, write, summarise."""
    template = read_image(args.template)
    image = read_image(args.image)
    t_shape, i_shape = template.shape[:2], image.shape[:2]
    masks = {
        f"{side}_mask": read_mask(path, shape, f"--{side}-mask", side)
        for side, path, shape in (
            ("template", args.template_mask, t_shape),
            ("image", args.image_mask, i_shape),
        )
        if path is not None
    }
    init = start_warp(args.init, t_shape, i_shape)
    try:
        res = ej.align(
            *_matching_channels(template, image),
            motion=args.motion,
            method=args.method,
            init=init,
            interpolation=args.interpolation,
            **masks,
            **_library_options(args),
        )
    except (TypeError, ValueError) as err:
        raise CliError(str(err)) from None
    ok, reason = verdict(res, t_shape, i_shape, None if isinstance(init, str) else init)
    warp = np.asarray(res.warp, dtype=np.float64)
    if args.warp_out:
        write_warp(args.warp_out, warp, args.motion, args.method, res)
    if args.out and ok:
        aligned = ej.warp_image(image, warp, t_shape, interpolation=args.interpolation)
        write_image(args.out, _to_dtype(np.asarray(aligned), image.dtype))
    print(
        f"{args.image} -> {args.template}: {ej.Status.describe(res.status)}, rho "
        f"{float(res.rho):.6f}, {int(res.iterations)} iterations, warp {_format_warp(warp)}"
    )
    if not ok:
        raise CliError(f"alignment failed: {reason}. {ALIGN_HINT}", code=1)
    return 0


def start_warp(text: str | None, template_shape, image_shape):
    """``--init`` as :func:`ecc_jax.align`'s ``init``: ``"search"``, a 3x3 warp from inline
    JSON (text starting with ``[`` or ``{``) or from a JSON file; without ``--init``,
    ``"search"`` for a template smaller than the image in either dimension, else None."""
    if text is None:
        smaller = any(t < i for t, i in zip(template_shape, image_shape, strict=True))
        return "search" if smaller else None
    if text.lstrip().startswith(("[", "{")):
        try:
            content = json.loads(text)
        except ValueError as err:
            raise CliError(f"--init {text!r} is not valid JSON: {err}") from None
        return warp_from_json(content, "--init")
    if text == "search":
        return text
    return read_warp(text)


def read_image(path: str) -> np.ndarray:
    """Read a 2-D grey or colour image (:func:`ecc_jax.stack.read_image`). CliError if
    unreadable."""
    try:
        return stack.read_image(path)
    except ValueError as err:
        raise CliError(str(err)) from None


def read_mask(path: str, shape, option: str, side: str) -> np.ndarray:
    """A mask from an image file: (H, W) bool, True where the (grey level of the) pixel is
    non-zero. CliError unless it has ``shape`` (H, W), that of the ``side`` image."""
    mask = _grey(read_image(path)) != 0
    if mask.shape != tuple(shape):
        raise CliError(
            f"{option} {path!r} is {mask.shape[1]}x{mask.shape[0]} but the {side} is "
            f"{shape[1]}x{shape[0]}: a mask must have the size of its image"
        )
    return mask


def _grey(img: np.ndarray) -> np.ndarray:
    """Luminance of a colour image (float32, float64 for float64 input); grey unchanged."""
    if img.ndim == 2:
        return img
    dtype = np.promote_types(img.dtype, np.float32)
    return img[..., :3].astype(dtype) @ GREY_WEIGHTS.astype(dtype)


def _matching_channels(template: np.ndarray, image: np.ndarray):
    """Both as given if their channel counts agree, else both converted to grey."""
    channels = [1 if a.ndim == 2 else a.shape[-1] for a in (template, image)]
    if channels[0] == channels[1]:
        return template, image
    return _grey(template), _grey(image)


def _to_dtype(x: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """``x`` in ``dtype``: rounded and clipped for integers, float32 for float16."""
    dtype = np.dtype(dtype)
    if dtype.kind == "b":
        return x > 0.5
    if dtype.kind in "iu":
        info = np.iinfo(dtype)
        return np.clip(np.rint(x), info.min, info.max).astype(dtype)
    return x.astype(np.promote_types(dtype, np.float32))


def write_image(path: str, img: np.ndarray) -> None:
    """Write ``img`` with scikit-image/imageio (format from the extension). CliError on failure."""
    from skimage import io

    try:
        io.imsave(path, img, check_contrast=False)
    except Exception as err:
        raise CliError(f"cannot write image {path!r}: {err}") from None


def read_warp(path: str) -> np.ndarray:
    """The 3x3 warp of a JSON file (:func:`warp_from_json`). CliError if unreadable."""
    try:
        with open(path) as f:
            content = json.load(f)
    except OSError as err:
        raise CliError(
            f"cannot read the --init file {path!r}: {stack.os_reason(err)} (--init takes "
            "'search', inline JSON or a JSON file)"
        ) from None
    except ValueError as err:
        raise CliError(f"warp JSON {path!r} is not valid JSON: {err}") from None
    return warp_from_json(content, f"warp JSON {path!r}")


def warp_from_json(content, source: str) -> np.ndarray:
    """A warp as 3x3 float64 from parsed JSON: ``{"warp": [...]}`` or a bare 3x3 or 2x3
    list. CliError naming ``source`` unless it is finite and invertible."""
    if isinstance(content, dict):
        if "warp" not in content:
            raise CliError(f"{source} has no 'warp' key")
        content = content["warp"]
    try:
        warp = np.array(content, dtype=np.float64)
    except (TypeError, ValueError):
        warp = np.zeros(0)
    if warp.shape == (2, 3):
        warp = np.vstack([warp, [0.0, 0.0, 1.0]])
    if warp.shape != (3, 3) or not np.all(np.isfinite(warp)) or np.linalg.det(warp) == 0:
        raise CliError(
            f"{source}: the warp must be a finite, invertible 3x3 or 2x3 list of numbers"
        )
    return warp


def write_warp(path: str, warp: np.ndarray, motion: str, method: str, res) -> None:
    """Write the warp JSON (non-finite rho as null)."""
    rho = float(res.rho)
    record = {
        "warp": warp.tolist(),
        "motion": motion,
        "method": method,
        "rho": rho if np.isfinite(rho) else None,
        "status": ej.Status.describe(res.status),
        "iterations": int(res.iterations),
    }
    try:
        with open(path, "w") as f:
            f.write(json.dumps(record, indent=2) + "\n")
    except OSError as err:
        raise CliError(f"cannot write warp JSON {path!r}: {err}") from None


def _format_warp(warp: np.ndarray) -> str:
    rows = warp[:2] if np.allclose(warp[2], [0, 0, 1]) else warp
    return "[" + ", ".join("[" + ", ".join(f"{v:.6g}" for v in row) + "]" for row in rows) + "]"


# ----------------------------------------------------------------------------- stack
def run_stack(args: argparse.Namespace) -> int:
    """The ``stack`` command: align every frame, write the aligned stack and the CSV."""
    csv_path = args.csv or _default_csv(args.out)
    reference = _stack_reference(args.reference)
    if os.path.realpath(args.input) == os.path.realpath(args.out):
        raise CliError(f"--out {args.out!r} is INPUT: choose another folder")
    try:
        frames = stack.open_stack(args.input)
        if args.overwrite and os.path.exists(csv_path):
            os.remove(csv_path)
        if os.path.exists(csv_path):
            print(f"resuming from {csv_path}")
        if not args.out.lower().endswith(TIFF_SUFFIXES):
            os.makedirs(args.out, exist_ok=True)
        res = ej.align_stack(
            frames,
            reference,
            motion=args.motion,
            method=args.method,
            batch_size=args.batch_size,
            track=not args.no_track,
            on_failure=args.on_failure,
            out=csv_path,
            progress=not args.no_progress,
            interpolation=args.interpolation,
            **_library_options(args),
        )
        shape = reference.shape[:2] if isinstance(reference, np.ndarray) else None
        aligned = ej.warp_stack(
            frames, res, shape, interpolation=args.interpolation, batch_size=args.batch_size
        )
        _write_stack(args.out, aligned, frames.dtype, len(res))
    except (TypeError, ValueError, OSError) as err:
        raise CliError(str(err)) from None
    grid = frames.shape[1:3] if shape is None else shape
    reasons = {k: why for k, (ok, why) in enumerate(_frame_verdicts(res, grid)) if not ok}
    print(_stack_summary(res, reasons, args.out, csv_path))
    if reasons:
        raise CliError(f"{len(reasons)} of {len(res)} frames failed", code=1)
    return 0


def _frame_verdicts(res, template_shape):
    """:func:`verdict` of every frame of the StackAlignment ``res`` (the start: the identity)."""
    frame_shape = tuple(res.settings["frame_shape"][:2])
    for k in range(len(res)):
        frame = types.SimpleNamespace(
            status=res.status[k], rho=res.rho[k], iterations=res.iterations[k], warp=res.warps[k]
        )
        yield verdict(frame, template_shape, frame_shape)


def _default_csv(out: str) -> str:
    """FILE.csv beside FILE.tif, or DIR/warps.csv."""
    if out.lower().endswith(TIFF_SUFFIXES):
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


def _write_stack(out: str, chunks, dtype, n: int) -> None:
    """The aligned chunks in ``dtype``: one multi-page TIFF, or a folder of frames
    ``frame_NNNNNN.png`` (8/16-bit) or ``.tif`` (other dtypes)."""
    frames = (f for chunk in chunks for f in _to_dtype(chunk, dtype))
    if not out.lower().endswith(TIFF_SUFFIXES):
        ext = "png" if np.dtype(dtype) in (np.uint8, np.uint16) else "tif"
        for k, frame in enumerate(frames):
            write_image(os.path.join(out, f"frame_{k:06d}.{ext}"), frame)
        return
    import tifffile

    first = next(frames)
    bigtiff = n * first.nbytes > 2**31  # classic TIFF offsets end at 4 GiB
    photometric = "rgb" if first.ndim == 3 else "minisblack"
    with tifffile.TiffWriter(out, bigtiff=bigtiff) as tif:
        for frame in itertools.chain([first], frames):
            tif.write(frame, contiguous=True, photometric=photometric)


def _stack_summary(res, reasons: dict, out: str, csv_path: str) -> str:
    """Frames per status, how many failed the success rule, and (the first 20 of) the failed
    frames with the reason (``reasons``: frame index -> reason)."""
    counts = np.bincount(res.status, minlength=len(ej.Status))
    statuses = ", ".join(f"{counts[s]} {s.name}" for s in ej.Status if counts[s])
    lines = [f"{len(res)} frames -> {out}: {statuses}; {len(reasons)} failed; table {csv_path}"]
    if reasons:
        fallback = f"; kept with the {res.settings['on_failure']} warp"
        lines.append("failed frames (kept in the outputs):")
        for k, reason in itertools.islice(reasons.items(), 20):
            kept = fallback if res.status[k] not in OK_STATUSES else ""
            lines.append(f"  {k}: {reason}{kept}")
        if len(reasons) > 20:
            lines.append(f"  ... and {len(reasons) - 20} more (see the table)")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- demo
def demo_pair(seed: int = 0):
    """(template, image, true_warp): camera crop, affine-warped, gain/bias 0.8 I + 20, noise 3.

    The template is a central ``DEMO_SIZE`` crop of ``skimage.data.camera()`` halved to
    256x256; the image is the same scene seen through ``true_warp`` (template -> image).
    """
    from skimage import data, transform

    source = transform.downscale_local_mean(data.camera().astype(np.float32), 2)
    offset = (source.shape[0] - DEMO_SIZE) // 2
    theta = np.deg2rad(3.0)
    true_warp = np.array(
        [
            [1.02 * np.cos(theta), 0.02 - np.sin(theta), 3.5],
            [np.sin(theta), 0.98 * np.cos(theta), -2.25],
            [0.0, 0.0, 1.0],
        ]
    )
    shift = np.array([[1.0, 0.0, offset], [0.0, 1.0, offset], [0.0, 0.0, 1.0]])
    shape = (DEMO_SIZE, DEMO_SIZE)
    template = source[offset : offset + DEMO_SIZE, offset : offset + DEMO_SIZE]
    # image(y) = source(shift @ inv(W) @ y), hence image(W @ x) = template(x)
    pull = transform.AffineTransform(matrix=shift @ np.linalg.inv(true_warp))
    scene = transform.warp(source, pull, output_shape=shape, order=1, preserve_range=True)
    noise = np.random.default_rng(seed).normal(0.0, 3.0, shape)
    image = (0.8 * scene + 20.0 + noise).astype(np.float32)
    return template, image, true_warp


def corner_error(true_warp, warp, shape) -> float:
    """Largest distance (px) between the template corners mapped by the two warps."""
    h, w = shape
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], float)

    def through(W):
        W = np.asarray(W, float)
        p = corners @ (W if W.shape == (3, 3) else np.vstack([W, [0, 0, 1]])).T
        return p[:, :2] / p[:, 2:]

    return float(np.max(np.linalg.norm(through(true_warp) - through(warp), axis=1)))


def run_demo(args: argparse.Namespace) -> int:
    """The ``demo`` command: align the demo pair, print the outcome, write the montage."""
    template, image, true_warp = demo_pair(args.seed)
    res = ej.align(template, image, motion="affine", method="fa-ecc")
    status = ej.Status(int(res.status))
    warp = np.asarray(res.warp, dtype=np.float64)
    both = ej.warp_image(np.stack([image, np.ones_like(image)], -1), warp, template.shape)
    aligned, valid = np.asarray(both[..., 0]), np.asarray(both[..., 1]) > 0.5
    error = corner_error(true_warp, warp, template.shape)
    n = DEMO_SIZE
    print(f"ecc-jax demo: camera ({n}x{n}), affine warp, gain 0.8, bias 20, noise sigma 3")
    with np.printoptions(precision=5, suppress=True):
        print(f"true warp (template -> image):\n{true_warp[:2]}")
        print(f"recovered warp:\n{warp[:2]}")
    print(f"status {status.name}, rho {float(res.rho):.5f}, {int(res.iterations)} iterations")
    print(f"corner error {error:.4f} px")
    montage = _demo_montage(template, image, aligned, valid)
    write_image(args.out, montage)
    print(f"wrote {args.out}: template | image | aligned | |diff| before | |diff| after")
    ok, reason = verdict(res, template.shape, image.shape)
    if not ok:
        raise CliError(f"alignment failed: {reason}", code=1)
    if error > 1.0:
        raise CliError(f"alignment failed: corner error {error:.3g} px > 1 px", code=1)
    return 0


def gain_bias_residual(template: np.ndarray, x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``|template - (g x + b)|`` (H, W), 0 outside ``valid``: the residual after the gain g
    and bias b that fit ``x`` to ``template`` by least squares over the ``valid`` pixels
    (the photometric change ECC is invariant to, so it is not shown as misalignment)."""
    t, v = template[valid], x[valid]
    v_centred = v - v.mean()
    gain = v_centred @ (t - t.mean()) / max(v_centred @ v_centred, 1e-12)
    bias = t.mean() - gain * v.mean()
    return np.where(valid, np.abs(template - (gain * x + bias)), 0.0)


def _demo_montage(template, image, aligned, valid) -> np.ndarray:
    """The 5 labelled panels as one uint8 grey image; both |diff| panels are gain/bias fitted
    residuals on one scale (``DIFF_WHITE`` template standard deviations = white)."""
    everywhere = np.ones(template.shape, dtype=bool)
    white = 255 / (DIFF_WHITE * template.std())
    panels = [
        ("template", template),
        ("image", image),
        ("aligned", np.where(valid, aligned, 0.0)),
        ("|diff| before", gain_bias_residual(template, image, everywhere) * white),
        ("|diff| after", gain_bias_residual(template, aligned, valid) * white),
    ]
    return montage([p for _, p in panels], [name for name, _ in panels])


def montage(panels, labels) -> np.ndarray:
    """Equal-size grey panels side by side, ``PANEL_GAP`` apart, labelled in a top band.

    Panel values are grey levels (clipped to 0..255). The result has shape
    ``(LABEL_HEIGHT + h, n * w + (n - 1) * PANEL_GAP)``, dtype uint8.
    """
    h, w = panels[0].shape
    n = len(panels)
    out = np.full((LABEL_HEIGHT + h, n * w + (n - 1) * PANEL_GAP), 255, dtype=np.uint8)
    for k, panel in enumerate(panels):
        x0 = k * (w + PANEL_GAP)
        out[LABEL_HEIGHT:, x0 : x0 + w] = np.clip(np.rint(panel), 0, 255).astype(np.uint8)
    return _draw_labels(out, labels, w)


def _draw_labels(img: np.ndarray, labels, width: int) -> np.ndarray:
    """Write each label at the top-left of its panel (Pillow, a scikit-image dependency)."""
    from PIL import Image, ImageDraw

    canvas = Image.fromarray(img)
    draw = ImageDraw.Draw(canvas)
    for k, label in enumerate(labels):
        draw.text((k * (width + PANEL_GAP) + 2, 2), label, fill=0)
    return np.asarray(canvas)


if __name__ == "__main__":
    sys.exit(main())
