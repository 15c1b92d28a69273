"""The ``ecc-jax`` entry point: the parser of every command, and running one.

Each command module (:mod:`.demo`, :mod:`.align`, :mod:`.stack`, :mod:`.paper`) adds its
sub-parser and sets ``run``, the function that runs it on the parsed arguments; a
:class:`~.errors.CliError` it raises becomes the message on stderr and the exit code.
"""

from __future__ import annotations

import argparse
import os
import sys

import ecc_jax as ej

from . import align, demo, paper, stack
from .errors import CliError


def main(argv: list[str] | None = None) -> int:
    """Run ``ecc-jax`` with ``argv`` (default ``sys.argv[1:]``); return the exit code."""
    parser = build_parser()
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


def build_parser() -> argparse.ArgumentParser:
    """The ``ecc-jax`` parser: ``--version`` and one sub-parser per command."""
    parser = argparse.ArgumentParser(
        prog="ecc-jax",
        description="Image alignment by ECC maximization (Evangelidis & Psarakis 2008).",
        epilog="Exit codes: 0 success, 1 failed alignment, 2 usage or file errors.",
    )
    parser.add_argument("--version", action="version", version=f"ecc-jax {ej.__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    for command in (demo, align, stack, paper):
        command.add_parser(commands)
    return parser
