"""``ecc-jax paper``: the paper's simulations (Sec. IV), run by :mod:`ecc_jax.paper`.

Turns the options into :class:`ecc_jax.paper.Settings` (``--quick`` fills the gaps with a
small run), reads ``--image`` (grey 0..255) or uses ``skimage.data.camera()``, runs the
experiments, writes ``results.json``, ``poc.csv``, ``msd.csv`` and the figures into
``--out``, and prints the summary table.
"""

from __future__ import annotations

import os
import time

import numpy as np

from .. import io, paper
from ..align import CHOICES
from ..paper.runner import DEFAULT_IMAGE, IMAGE_NOTE, QUICK, Settings
from .errors import CliError
from .files import read_image


def add_parser(commands) -> None:
    """The ``paper`` command's options."""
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
        choices=list(CHOICES["method"]),
        default=list(paper.DEFAULT_METHODS),
        metavar="M",
        help=f"of {', '.join(CHOICES['method'])} (default: {' '.join(paper.DEFAULT_METHODS)})",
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
    p.set_defaults(run=run_paper)


def settings_from_args(args) -> Settings:
    """:class:`Settings` from the parsed ``ecc-jax paper`` arguments (``--quick`` fills gaps)."""
    quick = QUICK if args.quick else {}

    def pick(name, default):
        value = getattr(args, name)
        return value if value is not None else quick.get(name, default)

    return Settings(
        trials=pick("trials", Settings.trials),
        sigma_p=tuple(pick("sigma_p", Settings.sigma_p)),
        methods=tuple(args.methods),
        experiments=tuple(args.experiments),
        j_max=pick("j_max", Settings.j_max),
        j_cumulative=pick("j_cumulative", Settings.j_cumulative),
        seed=args.seed,
    )


def load_image(path: str | None) -> tuple[np.ndarray, str]:
    """(grey image 0..255 as float64, name): ``skimage.data.camera()`` or the file at ``path``."""
    if path is None:
        from skimage import data

        return data.camera().astype(np.float64), DEFAULT_IMAGE
    img = read_image(path)
    grey = io.grey(img).astype(np.float64)
    if img.dtype.kind in "iu":
        grey *= 255.0 / np.iinfo(img.dtype).max
    elif img.dtype.kind == "b" or grey.max() <= 1.0:
        grey *= 255.0
    return grey, os.path.basename(path)


def run_paper(args) -> int:
    """The ``paper`` command: run, write results.json, CSVs and PNGs, print the summary."""
    start = time.perf_counter()
    image, name = load_image(args.image)
    try:
        settings = settings_from_args(args)
        if min(image.shape) < settings.size:
            raise ValueError(
                f"the image {image.shape} is smaller than the {settings.size} px target"
            )
    except ValueError as err:
        raise CliError(str(err)) from None
    try:
        os.makedirs(args.out, exist_ok=True)
    except OSError as err:
        raise CliError(f"cannot create output folder {args.out!r}: {err}") from None
    results = paper.metadata(settings, name, image.shape)
    print(_header(settings, results), flush=True)
    results.update(paper.run_experiments(image, settings, progress=not args.no_progress))
    results["total_time_s"] = round(time.perf_counter() - start, 3)
    try:
        written = _write_all(results, args.out)
    except OSError as err:
        raise CliError(f"cannot write the results into {args.out!r}: {err}") from None
    print(paper.summary_table(results))
    print("wrote " + ", ".join(written))
    print(f"total time {results['total_time_s']:.1f} s")
    return 0


def _write_all(results: dict, out: str) -> list[str]:
    path = os.path.join(out, "results.json")
    paper.write_json(results, path)
    return [path, *paper.write_csvs(results, out), *paper.draw_figures(results, out)]


def _header(settings: Settings, results: dict) -> str:
    image = results["image"]
    lines = [
        "ecc-jax paper: Sec. IV of Evangelidis & Psarakis (TPAMI 2008), affine warps",
        f"image: {image['name']} {tuple(image['shape'])}"
        + (f" ({IMAGE_NOTE})" if image["name"] == DEFAULT_IMAGE else ""),
        f"{settings.trials} realisations, sigma_i = {settings.sigma_i:g}, "
        f"sigma_p = {' '.join(f'{s:g}' for s in settings.sigma_p)}, j_max = {settings.j_max}, "
        f"j_MAX = {settings.j_cumulative} (cumulative), seed {settings.seed}",
        f"methods: {' '.join(settings.methods)}; experiments: {' '.join(settings.experiments)}; "
        f"{results['settings']['dtype']} on {results['versions']['backend']}",
    ]
    return "\n".join(lines)
