"""``ecc-jax align TEMPLATE IMAGE``: align one pair, judge it by the success rule, write it.

Reads two image files (8/16-bit or float, grey or colour; a grey one makes both grey),
aligns IMAGE to TEMPLATE (:func:`ecc_jax.align`), prints a one-line summary, and writes
the aligned image (IMAGE's dtype, TEMPLATE's size; not when the rule fails) and the warp
JSON (:mod:`.files`) when asked.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

import ecc_jax as ej

from .. import io
from .errors import CliError
from .files import read_image, read_mask, read_warp, warp_from_json, write_image, write_warp
from .options import add_alignment_options, library_options
from .rule import SUCCESS_RULE, verdict

ALIGN_HINT = "If the images do match, try --init search, a closer --init, or --levels."


def add_parser(commands) -> None:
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
    p.add_argument(
        "--warp-out",
        metavar="JSON",
        help="write the warp, status, covariance of the parameters and corner_std (px) as JSON",
    )
    add_alignment_options(p)
    p.set_defaults(run=run_align)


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
            uncertainty=True,  # one pair: its error bars cost next to nothing
            **masks,
            **library_options(args),
        )
    except (TypeError, ValueError) as err:
        raise CliError(str(err)) from None
    ok, reason = verdict(res, t_shape, i_shape, None if isinstance(init, str) else init)
    warp = np.asarray(res.warp, dtype=np.float64)
    if args.warp_out:
        write_warp(args.warp_out, warp, args.motion, args.method, res)
    if args.out and ok:
        aligned = ej.warp_image(image, warp, t_shape, interpolation=args.interpolation)
        write_image(args.out, io.to_dtype(np.asarray(aligned), image.dtype))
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


def _matching_channels(template: np.ndarray, image: np.ndarray):
    """Both as given if their channel counts agree, else both converted to grey."""
    channels = [1 if a.ndim == 2 else a.shape[-1] for a in (template, image)]
    if channels[0] == channels[1]:
        return template, image
    return io.grey(template), io.grey(image)


def _format_warp(warp: np.ndarray) -> str:
    rows = warp[:2] if np.allclose(warp[2], [0, 0, 1]) else warp
    return "[" + ", ".join("[" + ", ".join(f"{v:.6g}" for v in row) + "]" for row in rows) + "]"
