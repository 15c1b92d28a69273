"""The ``ecc-jax`` command line.

Commands::

    ecc-jax --version
    ecc-jax demo [--out demo.png] [--seed N]
        Align a known affine warp of ``skimage.data.camera()`` (with a gain/bias change
        and noise), print the true and recovered warps, and write a 5-panel picture:
        template | image | aligned | |difference| before | |difference| after.
    ecc-jax align TEMPLATE IMAGE [--motion M] [--method X] [--init warp.json]
                  [--out aligned.png] [--warp-out warp.json] [--max-iters N]
                  [--levels L] [--blur-sigma S] [--interpolation linear|cubic]
        Align IMAGE to TEMPLATE (PNG, JPEG, TIFF; 8/16-bit or float; grey or colour),
        print a one-line summary, and optionally write the aligned image (IMAGE's dtype,
        TEMPLATE's size, 0 where the warp leaves IMAGE; not written when the alignment
        fails) and the warp as JSON.
    ecc-jax stack INPUT --out DIR|FILE.tif [--reference first|mean|INDEX|PATH] [--motion M]
                  [--method X] [--batch-size B] [--levels L] [--max-iters N]
                  [--on-failure last|identity] [--no-track] [--csv PATH] [--overwrite]
        Align every frame of a folder of images (sorted by name), a multi-page TIFF or a
        .npy stack to a reference (:func:`ecc_jax.align_stack`), write the aligned stack
        (a multi-page TIFF, or a folder of frame_NNNNNN.png/.tif) and the per-frame CSV of
        warps, rho, status and iterations; an existing CSV with the same settings is
        resumed. A failed frame is listed and kept, with the fallback warp.
    ecc-jax paper [--trials N] [--sigma-p S ...] [--methods M ...] [--out DIR]
                  [--image PATH] [--j-max J] [--j-cumulative J] [--seed K]
                  [--experiments noise photometric cumulative] [--quick] [--no-progress]
        The paper's simulations (Sec. IV, Figs. 1-3: MSD, PoC, cumulative PoC of
        FA-ECC, IC-ECC, FA-LK and SIC; ``skimage.data.camera()`` stands in for the
        unavailable "Takeo" image): figures as PNG, the numbers as results.json and CSV
        (:mod:`ecc_jax.paper`).

Warps follow the library's convention: a 3x3 matrix mapping template (x, y, 1) to image
coordinates (OpenCV's ``warpMatrix``). A warp JSON file is ``{"warp": 3x3 list, "motion",
"method", "rho", "status", "iterations"}``; ``--init`` also accepts a bare 3x3 or 2x3 list.

Compiled code is cached in ``~/.cache/ecc_jax`` (set ``ECC_JAX_NO_CACHE=1`` to disable).

Exit codes: 0 success; 1 failed alignment (status other than CONVERGED or MAX_ITERS; for
``stack``: of any frame, the outputs are still written); 2 usage errors, unreadable or
unwritable files, bad JSON.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys

import numpy as np

import ecc_jax as ej

from . import paper, stack

__all__ = ["main"]

OK_STATUSES = (ej.Status.CONVERGED, ej.Status.MAX_ITERS)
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

    align = commands.add_parser(
        "align",
        help="align IMAGE to TEMPLATE",
        description="Align IMAGE to TEMPLATE (PNG, JPEG or TIFF; grey or colour). The warp maps "
        "template (x, y, 1) to image coordinates (OpenCV's warpMatrix).",
    )
    align.add_argument("template", metavar="TEMPLATE", help="template (reference) image file")
    align.add_argument("image", metavar="IMAGE", help="image file to align to the template")
    align.add_argument("--init", metavar="JSON", help='initial warp: {"warp": ...} or a list')
    align.add_argument("--out", metavar="FILE", help="write the aligned image (IMAGE's dtype)")
    align.add_argument("--warp-out", metavar="JSON", help="write the warp and status as JSON")
    _add_alignment_options(align)
    align.set_defaults(run=run_align)
    _add_stack_parser(commands)
    _add_paper_parser(commands)
    return parser


def _add_alignment_options(p) -> None:
    """--motion, --method, --max-iters, --levels, --blur-sigma, --interpolation."""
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
    p.add_argument(
        "--max-iters",
        type=int,
        default=50,
        metavar="N",
        help="iteration budget (default: %(default)s)",
    )
    p.add_argument(
        "--levels", type=int, default=1, metavar="L", help="pyramid levels (default: %(default)s)"
    )
    p.add_argument(
        "--blur-sigma",
        type=float,
        default=0.0,
        metavar="S",
        help="prefilter, px (default: %(default)s)",
    )
    p.add_argument(
        "--interpolation",
        choices=["linear", "cubic"],
        default="linear",
        help="sampling kernel (default: %(default)s)",
    )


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
        epilog="Exit codes: 0 every frame aligned; 1 some frames failed (status NONFINITE, "
        "DEGENERATE or NO_OVERLAP): they are listed, kept in the outputs with the "
        "--on-failure warp, and their status is in the CSV; 2 usage errors, unreadable "
        "input, frames of differing shapes, or a CSV from other settings.",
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


# ----------------------------------------------------------------------------- align
def run_align(args: argparse.Namespace) -> int:
    """The ``align`` command: read, align, write, summarise."""
    template = read_image(args.template)
    image = read_image(args.image)
    t_work, i_work = _matching_channels(template, image)
    init = None if args.init is None else read_warp(args.init)
    try:
        res = ej.align(
            t_work,
            i_work,
            motion=args.motion,
            method=args.method,
            init=init,
            max_iters=args.max_iters,
            levels=args.levels,
            blur_sigma=args.blur_sigma,
            interpolation=args.interpolation,
        )
    except (TypeError, ValueError) as err:
        raise CliError(str(err)) from None
    status = ej.Status(int(res.status))
    warp = np.asarray(res.warp, dtype=np.float64)
    if args.warp_out:
        write_warp(args.warp_out, warp, args.motion, args.method, res)
    ok = status in OK_STATUSES
    if args.out and ok:
        aligned = ej.warp_image(image, warp, template.shape[:2], interpolation=args.interpolation)
        write_image(args.out, _to_dtype(np.asarray(aligned), image.dtype))
    print(
        f"{args.image} -> {args.template}: {status.name}, rho {float(res.rho):.6f}, "
        f"{int(res.iterations)} iterations, warp {_format_warp(warp)}"
    )
    if not ok:
        raise CliError(f"alignment failed with status {status.name}", code=1)
    return 0


def read_image(path: str) -> np.ndarray:
    """Read a 2-D grey or colour image (:func:`ecc_jax.stack.read_image`). CliError if
    unreadable."""
    try:
        return stack.read_image(path)
    except ValueError as err:
        raise CliError(str(err)) from None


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
    """A 3x3 or 2x3 warp from a JSON file: ``{"warp": [...]}`` or a bare list."""
    try:
        with open(path) as f:
            content = json.load(f)
    except (OSError, ValueError) as err:
        raise CliError(f"cannot read warp JSON {path!r}: {err}") from None
    if isinstance(content, dict):
        if "warp" not in content:
            raise CliError(f"warp JSON {path!r} has no 'warp' key")
        content = content["warp"]
    try:
        warp = np.array(content, dtype=np.float64)
    except (TypeError, ValueError):
        warp = None
    if warp is None or warp.shape not in ((3, 3), (2, 3)) or not np.all(np.isfinite(warp)):
        raise CliError(f"warp in {path!r} must be a finite 3x3 or 2x3 list of numbers")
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
            max_iters=args.max_iters,
            levels=args.levels,
            blur_sigma=args.blur_sigma,
            interpolation=args.interpolation,
        )
        shape = reference.shape[:2] if isinstance(reference, np.ndarray) else None
        aligned = ej.warp_stack(
            frames, res, shape, interpolation=args.interpolation, batch_size=args.batch_size
        )
        _write_stack(args.out, aligned, frames.dtype, len(res))
    except (TypeError, ValueError, OSError) as err:
        raise CliError(str(err)) from None
    print(_stack_summary(res, args.out, csv_path))
    if res.failed.size:
        raise CliError(f"{res.failed.size} of {len(res)} frames failed", code=1)
    return 0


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


def _stack_summary(res, out: str, csv_path: str) -> str:
    """Frames per status, the failed frames, and where the outputs went."""
    counts = np.bincount(res.status, minlength=len(ej.Status))
    statuses = ", ".join(f"{counts[s]} {s.name}" for s in ej.Status if counts[s])
    line = f"{len(res)} frames -> {out}: {statuses}; table {csv_path}"
    failed = res.failed
    if failed.size:
        shown = ", ".join(str(k) for k in failed[:20]) + (", ..." if failed.size > 20 else "")
        rule = res.settings["on_failure"]
        line += f"\nfailed frames (kept, with the {rule} warp): {shown}"
    return line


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
    if status not in OK_STATUSES or error > 1.0:
        raise CliError(f"alignment failed (status {status.name}, corner error {error:.3g} px)", 1)
    return 0


def _zscore(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    mean, std = x[valid].mean(), x[valid].std()
    return np.where(valid, (x - mean) / max(std, 1e-12), 0.0)


def _demo_montage(template, image, aligned, valid) -> np.ndarray:
    """The 5 labelled panels as one uint8 grey image."""
    everywhere = np.ones(template.shape, dtype=bool)
    z_t = _zscore(template, everywhere)
    before = np.abs(z_t - _zscore(image, everywhere))
    after = np.where(valid, np.abs(_zscore(template, valid) - _zscore(aligned, valid)), 0.0)
    panels = [
        ("template", template),
        ("image", image),
        ("aligned", np.where(valid, aligned, 0.0)),
        ("|diff| before", before * 255 / 3),  # 3 standard deviations = white
        ("|diff| after", after * 255 / 3),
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
