"""The alignment options the ``align`` and ``stack`` commands share.

Their choices and defaults are :func:`ecc_jax.align`'s (``ecc_jax.align.CHOICES`` and
``DEFAULTS``); the numeric options are passed on only when given.
"""

from __future__ import annotations

import argparse

from ..align import CHOICES, DEFAULTS


def add_alignment_options(p) -> None:
    """--motion, --method, --max-iters, --tol, --levels, --blur-sigma, --interpolation.

    The numeric options default to None: only those given are passed on, so the library's
    own defaults apply to the others.
    """
    p.add_argument(
        "--motion",
        choices=list(CHOICES["motion"]),
        default=DEFAULTS["motion"],
        help="warp model (default: %(default)s)",
    )
    p.add_argument(
        "--method",
        choices=list(CHOICES["method"]),
        default=DEFAULTS["method"],
        help="algorithm (default: %(default)s)",
    )
    library = "(default: the library's, see README)"
    p.add_argument("--max-iters", type=int, metavar="N", help=f"iteration budget {library}")
    p.add_argument(
        "--tol", type=float, metavar="T", help=f"stop when the update is below T {library}"
    )
    p.add_argument(
        "--levels",
        type=number_or_auto(int),
        metavar="L",
        help=f"pyramid levels, an integer or 'auto' {library}",
    )
    p.add_argument(
        "--blur-sigma",
        type=number_or_auto(float),
        metavar="S",
        help=f"Gaussian prefilter in px, a number or 'auto' {library}",
    )
    p.add_argument(
        "--interpolation",
        choices=list(CHOICES["interpolation"]),
        default=DEFAULTS["interpolation"],
        help="sampling kernel (default: %(default)s)",
    )


def number_or_auto(kind):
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


def library_options(args: argparse.Namespace) -> dict:
    """The numeric alignment options the user gave (the others keep the library's defaults)."""
    names = ("max_iters", "tol", "levels", "blur_sigma")
    return {name: getattr(args, name) for name in names if getattr(args, name) is not None}
