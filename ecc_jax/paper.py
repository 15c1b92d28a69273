"""The paper's simulations (Sec. IV) end to end: ``ecc-jax paper`` runs them and draws Figs. 1-3.

Three experiments, each selectable, on the protocol of :mod:`ecc_jax.experiments`
(affine warps, sigma_i = 8 grey levels, 5000 realisations by default):

- ``noise`` (Fig. 1): MSD in dB against the iteration for three sigma_p (panels a-c,
  conditioned on all methods converging, T_MSD = 1 px^2, j_max = 15) and the PoC against
  sigma_p (panel d).
- ``photometric`` (Fig. 2): the same with the distortion ``(I + 20)^0.9`` on the reference
  (solid lines) and on the warped image (dashed lines).
- ``cumulative`` (Fig. 3): the cumulative PoC against the iteration up to j_MAX = 100 for
  three sigma_p, (a) noise only with T_MSD = (1/18)^2 px^2, (b) distorted reference with
  T_MSD = (1/10)^2 px^2.

The paper's "Takeo" image is not available; ``skimage.data.camera()`` stands in for it.
A *run* is one scenario (photometric setting) at one sigma_p: its realisations are drawn
once, in chunks of 500, chunk c from ``fold_in(key(seed, scenario, sigma_p), c)`` (so every
method sees the same pairs, Fig. 3(a) sees the pairs of Fig. 1, a sigma_p's pairs do not
depend on the other sigma_p listed, and the first 500 k realisations of a longer run are
those of a shorter one), and every method aligns
them for the largest iteration count any selected experiment needs; an experiment reads
the first ``j_max + 1`` columns of e(j) (with ``tol = 0`` the first iterations of a longer
run are those of a shorter one). The figure code only reads the JSON-able results, so the
figures can be redrawn from ``results.json`` (:func:`draw_figures`).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import platform
import sys
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .experiments import default_margin, errors, make_pairs, summarize

__all__ = [
    "DEFAULT_METHODS",
    "EXPERIMENTS",
    "Settings",
    "View",
    "draw_figures",
    "run_command",
    "run_experiments",
    "views",
]

EXPERIMENTS = ("noise", "photometric", "cumulative")
DEFAULT_METHODS = ("fa-ecc", "ic-ecc", "fa-lk", "sic")
DEFAULT_SIGMAS = (2.0, 4.0, 6.0, 8.0, 10.0, 12.0)
CROP_SIGMA = 12.0  # see crop_margin
PANEL_SIGMAS = (2.0, 6.0, 10.0)  # Fig. 1/2 (a)-(c); Fig. 3's three values (not stated in the text)
QUICK = {"trials": 40, "sigma_p": PANEL_SIGMAS, "j_cumulative": 30}
SCENARIOS = {"noise": None, "reference": "reference", "warped": "warped"}  # -> make_pairs
SCENARIO_IDS = {"noise": 0, "reference": 1, "warped": 2}  # folded into the PRNG key
T_CUMULATIVE = {"noise": (1 / 18) ** 2, "reference": (1 / 10) ** 2}  # Fig. 3 (a), (b)
DEFAULT_IMAGE = "skimage.data.camera()"
IMAGE_NOTE = "skimage.data.camera() stands in for the paper's 'Takeo' image, which is not available"
FIGURES = {
    "noise": "fig1_noise.png",
    "photometric": "fig2_photometric.png",
    "cumulative": "fig3_cumulative.png",
}
LABELS = {"fa-ecc": "FA-ECC", "ic-ecc": "IC-ECC", "fa-lk": "FA-LK", "sic": "SIC"}
COLOURS = {
    "fa-ecc": "tab:red",
    "ic-ecc": "tab:blue",
    "fa-lk": "tab:green",
    "sic": "black",
    "optimistix": "tab:purple",
}
STYLES = ("-", "--", ":", "-.")  # per scenario (Figs. 1, 2) or per sigma_p (Fig. 3)
# (marker, size, z-order): identical curves (IC-ECC and SIC often are) stay distinguishable
MARKERS = {"fa-ecc": ("o", 7, 0), "ic-ecc": ("s", 5, 1), "fa-lk": ("^", 5, 0), "sic": ("x", 4, 2)}
OTHER_MARKER = ("D", 4, 0)


# ----------------------------------------------------------------------------- settings
@dataclasses.dataclass(frozen=True)
class Settings:
    """Everything a run of the paper's experiments depends on (the defaults are the paper's)."""

    trials: int = 5000
    sigma_p: tuple[float, ...] = DEFAULT_SIGMAS
    methods: tuple[str, ...] = DEFAULT_METHODS
    experiments: tuple[str, ...] = EXPERIMENTS
    j_max: int = 15
    j_cumulative: int = 100
    t_msd: float = 1.0
    sigma_i: float = 8.0
    size: int = 100
    seed: int = 0
    chunk: int = 500

    def __post_init__(self):
        for name in ("trials", "j_max", "j_cumulative", "chunk"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if not self.sigma_p or min(self.sigma_p) < 0:
            raise ValueError(f"sigma_p must be non-negative values, got {self.sigma_p}")
        object.__setattr__(self, "sigma_p", tuple(sorted({float(s) for s in self.sigma_p})))
        object.__setattr__(self, "methods", tuple(dict.fromkeys(self.methods)))
        object.__setattr__(self, "experiments", tuple(dict.fromkeys(self.experiments)))

    @property
    def panel_sigmas(self) -> tuple[float, ...]:
        """sigma_p of the MSD panels and of Fig. 3: 2, 6, 10 if listed, else up to three."""
        listed = tuple(s for s in PANEL_SIGMAS if s in self.sigma_p)
        if listed:
            return listed
        s = self.sigma_p
        return tuple(dict.fromkeys((s[0], s[len(s) // 2], s[-1])))


class View(NamedTuple):
    """What one experiment reads for one scenario: these sigma_p, j_max, T_MSD."""

    experiment: str
    scenario: str
    sigmas: tuple[float, ...]
    j_max: int
    t_msd: float


def views(settings: Settings) -> list[View]:
    """The (experiment, scenario) combinations the selected experiments plot."""
    s = settings
    out = []
    if "noise" in s.experiments:
        out.append(View("noise", "noise", s.sigma_p, s.j_max, s.t_msd))
    if "photometric" in s.experiments:
        for scenario in ("reference", "warped"):
            out.append(View("photometric", scenario, s.sigma_p, s.j_max, s.t_msd))
    if "cumulative" in s.experiments:
        for scenario, t in T_CUMULATIVE.items():
            out.append(View("cumulative", scenario, s.panel_sigmas, s.j_cumulative, t))
    return out


def runs_needed(selected: list[View]) -> dict[tuple[str, float], int]:
    """(scenario, sigma_p) -> the most iterations any view needs of it."""
    runs: dict[tuple[str, float], int] = {}
    for view in selected:
        for sigma in view.sigmas:
            key = (view.scenario, sigma)
            runs[key] = max(runs.get(key, 0), view.j_max)
    return runs


# ----------------------------------------------------------------------------- runner
class RunResult(NamedTuple):
    """The errors e(j) of every method on one run's realisations, and its wall time."""

    errors: dict[str, np.ndarray]  # method -> (trials, j + 1)
    wall_time_s: float


def run_key(seed: int, scenario: str, sigma_p: float):
    """The PRNG key of a run: the seed, folded with the scenario and sigma_p (in 1/1000 px)."""
    key = jax.random.fold_in(jax.random.key(seed), SCENARIO_IDS[scenario])
    return jax.random.fold_in(key, round(sigma_p * 1000))


def chunk_sizes(trials: int, chunk: int) -> list[int]:
    """Realisations per chunk: ``chunk`` each, the remainder last."""
    return [chunk] * (trials // chunk) + ([trials % chunk] if trials % chunk else [])


def simulate(image, settings: Settings, run: tuple[str, float], j: int, pool, bar) -> RunResult:
    """Draw a run's realisations chunk by chunk and align them with every method.

    The (chunk, method) alignments go to ``pool``; at most two chunks are in flight, so
    memory stays bounded and the workers do not wait at chunk boundaries.
    """
    start = time.perf_counter()
    key = run_key(settings.seed, *run)
    parts: dict[str, list[np.ndarray]] = {m: [] for m in settings.methods}
    in_flight: deque[list[Future]] = deque()

    def collect(futures: list[Future]) -> None:
        for method, future in zip(settings.methods, futures, strict=True):
            parts[method].append(future.result())
            bar.update(1)

    for c, n in enumerate(chunk_sizes(settings.trials, settings.chunk)):
        pairs = draw_pairs(jax.random.fold_in(key, c), image, n, settings, run)
        in_flight.append([pool.submit(_host_errors, pairs, m, j) for m in settings.methods])
        if len(in_flight) > 1:
            collect(in_flight.popleft())
    while in_flight:
        collect(in_flight.popleft())
    return RunResult({m: np.concatenate(v) for m, v in parts.items()}, time.perf_counter() - start)


def draw_pairs(key, image, n: int, settings: Settings, run: tuple[str, float]):
    """``n`` realisations of ``run`` = (scenario, sigma_p), by :func:`.experiments.make_pairs`."""
    scenario, sigma_p = run
    return make_pairs(
        key,
        image,
        n,
        sigma_p,
        size=settings.size,
        sigma_i=settings.sigma_i,
        photometric=SCENARIOS[scenario],
        margin=crop_margin(sigma_p),
    )


def crop_margin(sigma_p: float) -> int:
    """The warped image's crop margin: make_pairs' default ``16 + 4 sigma_p`` px, but at least
    that of sigma_p = 12, so all sigma_p <= 12 share one shape (one compilation per method)
    and a sigma_p's realisations do not depend on the other sigma_p of the run."""
    return default_margin(max(sigma_p, CROP_SIGMA))


def _host_errors(pairs, method: str, j: int) -> np.ndarray:
    return np.asarray(errors(pairs, method, j))


def workers() -> int:
    """Concurrent alignments: one per CPU core on the CPU (where each runs its pairs one after
    another on one core: 2x faster on 2 cores than one at a time), else 1."""
    if jax.default_backend() != "cpu":
        return 1
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def run_experiments(image, settings: Settings, progress: bool = True) -> dict:
    """Run everything the selected experiments need; return the JSON-able results."""
    from tqdm import tqdm

    selected = views(settings)
    needed = runs_needed(selected)
    units = len(needed) * len(chunk_sizes(settings.trials, settings.chunk)) * len(settings.methods)
    runs = {}
    bar = tqdm(total=units, unit="chunk", disable=not progress, file=sys.stderr)
    with bar, ThreadPoolExecutor(workers()) as pool:
        for run, j in needed.items():
            bar.set_description(f"{run[0]} sigma_p={run[1]:g}")
            runs[run] = simulate(image, settings, run, j, pool, bar)
    experiments: dict[str, dict] = {}
    for view in selected:
        entry = experiments.setdefault(
            view.experiment, {"figure": FIGURES[view.experiment], "scenarios": {}}
        )
        entry["scenarios"][view.scenario] = _view_results(view, runs)
    return {"experiments": experiments, "runs": _run_records(needed, runs)}


def _view_results(view: View, runs: dict[tuple[str, float], RunResult]) -> dict:
    """The figures of merit of one view, one record per sigma_p."""
    records = []
    for sigma in view.sigmas:
        run = runs[view.scenario, sigma]
        summary = summarize({m: e[:, : view.j_max + 1] for m, e in run.errors.items()}, view.t_msd)
        records.append(_summary_record(sigma, summary, run.wall_time_s))
    return {"j_max": view.j_max, "t_msd": view.t_msd, "by_sigma_p": records}


def _summary_record(sigma: float, summary, wall_time_s: float) -> dict:
    """A :class:`~ecc_jax.experiments.Summary` as plain numbers (NaN -> None)."""
    msd_db = np.asarray(summary.msd_db, dtype=float)
    methods = summary.methods
    return {
        "sigma_p": sigma,
        "poc": {m: float(v) for m, v in zip(methods, np.asarray(summary.poc), strict=True)},
        "n_all_converged": int(summary.n_all_converged),
        "msd_db": {m: _finite_list(row) for m, row in zip(methods, msd_db, strict=True)},
        "msd_floor_db": {m: _finite(row[-1]) for m, row in zip(methods, msd_db, strict=True)},
        "cumulative_poc": {
            m: _finite_list(row)
            for m, row in zip(methods, np.asarray(summary.cumulative_poc), strict=True)
        },
        "run_wall_time_s": round(wall_time_s, 3),
    }


def _run_records(needed: dict, runs: dict) -> list[dict]:
    return [
        {"scenario": sc, "sigma_p": s, "j_max": j, "wall_time_s": round(runs[sc, s].wall_time_s, 3)}
        for (sc, s), j in needed.items()
    ]


def _finite(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _finite_list(row) -> list[float | None]:
    return [_finite(x) for x in row]


# ----------------------------------------------------------------------------- outputs
def metadata(settings: Settings, image_name: str, image_shape) -> dict:
    """Settings, image and versions for ``results.json``."""
    import matplotlib

    from . import __version__

    return {
        "settings": {
            **dataclasses.asdict(settings),
            "motion": "affine",
            "t_msd_cumulative": T_CUMULATIVE,
            "panel_sigma_p": settings.panel_sigmas,
            "crop_margin_px": f"16 + 4 max(sigma_p, {CROP_SIGMA:g})",
            "dtype": str(np.dtype(jnp.result_type(float))),
        },
        "image": {
            "name": image_name,
            "shape": list(image_shape),
            "note": IMAGE_NOTE if image_name == DEFAULT_IMAGE else "user image (--image)",
        },
        "versions": {
            "ecc_jax": __version__,
            "jax": jax.__version__,
            "numpy": np.__version__,
            "matplotlib": matplotlib.__version__,
            "python": platform.python_version(),
            "platform": platform.platform(),
            "backend": jax.default_backend(),
            "device": str(jax.devices()[0].device_kind),
        },
    }


def write_json(results: dict, path: str) -> None:
    with open(path, "w") as f:
        f.write(json.dumps(results, indent=1) + "\n")


def write_csvs(results: dict, out: str) -> list[str]:
    """``poc.csv`` (one row per experiment, scenario, sigma_p, method) and ``msd.csv``
    (one row per ... and iteration j, with the MSD in dB and the cumulative PoC)."""
    poc_rows, msd_rows = [], []
    for name, experiment in results["experiments"].items():
        for scenario, view in experiment["scenarios"].items():
            for rec in view["by_sigma_p"]:
                head = [name, scenario, rec["sigma_p"]]
                for m, poc in rec["poc"].items():
                    poc_rows.append(
                        [*head, view["j_max"], view["t_msd"], m, poc, rec["n_all_converged"]]
                        + [rec["msd_floor_db"][m]]
                    )
                    for j, (db, cum) in enumerate(
                        zip(rec["msd_db"][m], rec["cumulative_poc"][m], strict=True)
                    ):
                        msd_rows.append([*head, m, j, db, cum])
    common = ["experiment", "scenario", "sigma_p"]
    poc_head = [*common, "j_max", "t_msd", "method", "poc", "n_all_converged", "msd_floor_db"]
    msd_head = [*common, "method", "j", "msd_db", "cumulative_poc"]
    paths = [os.path.join(out, "poc.csv"), os.path.join(out, "msd.csv")]
    for path, head, rows in zip(paths, [poc_head, msd_head], [poc_rows, msd_rows], strict=True):
        with open(path, "w", newline="") as f:
            csv.writer(f).writerows([head, *rows])
    return paths


def summary_table(results: dict) -> str:
    """PoC (%) / MSD floor (dB) per method and sigma_p, one block per experiment and scenario."""
    lines = []
    for name, experiment in results["experiments"].items():
        for scenario, view in experiment["scenarios"].items():
            methods = list(view["by_sigma_p"][0]["poc"])
            t = view["t_msd"]
            lines.append(
                f"{name} / {scenario}: PoC % / MSD floor dB at j = {view['j_max']}, "
                f"T_MSD = {t:.4g} px^2"
            )
            lines.append("  sigma_p " + "".join(f"{_label(m):>17}" for m in methods) + "   n_all")
            for rec in view["by_sigma_p"]:
                cells = "".join(
                    f"{rec['poc'][m]:>8.1f} / {_db(rec['msd_floor_db'][m]):>6}" for m in methods
                )
                lines.append(f"  {rec['sigma_p']:>7g} {cells}   {rec['n_all_converged']}")
    return "\n".join(lines)


def _db(x: float | None) -> str:
    return "-" if x is None else f"{x:.1f}"


def _label(method: str) -> str:
    return LABELS.get(method, method)


# ----------------------------------------------------------------------------- figures
def draw_figures(results: dict, out: str) -> list[str]:
    """One PNG per experiment in ``results`` (Fig. 1, 2: MSD panels + PoC; Fig. 3: cumulative)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for name, experiment in results["experiments"].items():
        draw = _draw_cumulative if name == "cumulative" else _draw_msd_poc
        fig = draw(experiment["scenarios"], plt)
        fig.suptitle(_figure_title(name, results))
        path = os.path.join(out, experiment["figure"])
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def _figure_title(name: str, results: dict) -> str:
    settings, image = results["settings"], results["image"]
    what = {
        "noise": "Fig. 1: noise only",
        "photometric": "Fig. 2: photometric distortion $(I + 20)^{0.9}$ and noise",
        "cumulative": "Fig. 3: cumulative PoC",
    }[name]
    picture = image["name"]
    if picture == DEFAULT_IMAGE:
        picture = f"{DEFAULT_IMAGE} (standing in for the paper's 'Takeo')"
    return (
        f"{what}, $\\sigma_i$ = {settings['sigma_i']:g} grey levels, affine\n"
        f"image {picture}, {settings['trials']} realisations"
    )


def _draw_msd_poc(scenarios: dict, plt):
    """Fig. 1/2: MSD (dB) vs iteration for the panel sigma_p, then PoC vs sigma_p."""
    first = next(iter(scenarios.values()))
    panel_sigmas = _panel_sigmas([r["sigma_p"] for r in first["by_sigma_p"]])
    n = len(panel_sigmas) + 1
    ncols = 2 if n == 4 else n
    nrows = math.ceil(n / ncols)
    size = (5.2 * ncols, 3.9 * nrows + 1.2)
    fig, axes = plt.subplots(nrows, ncols, figsize=size, squeeze=False, layout="constrained")
    axes = axes.ravel()
    for k, sigma in enumerate(panel_sigmas):
        _msd_panel(axes[k], scenarios, sigma, chr(ord("a") + k))
    _poc_panel(axes[n - 1], scenarios, chr(ord("a") + n - 1))
    for ax in axes[n:]:
        ax.set_visible(False)
    names = {"reference": "distorted reference", "warped": "distorted warped image"}
    styles = {names.get(s, s): st for s, st in zip(scenarios, STYLES, strict=False)}
    _legend(fig, _methods(first), styles)
    return fig


def _panel_sigmas(sigmas: list[float]) -> tuple[float, ...]:
    return Settings(sigma_p=tuple(sigmas)).panel_sigmas


def _msd_panel(ax, scenarios: dict, sigma: float, letter: str) -> None:
    """MSD (dB) against j at one sigma_p, one line style per scenario."""
    counts = []
    for style, view in zip(STYLES, scenarios.values(), strict=False):
        rec = _record_at(view, sigma)
        counts.append(str(rec["n_all_converged"]))
        for m, db in rec["msd_db"].items():
            _plot(ax, m, None, [np.nan if v is None else v for v in db], style)
    ax.set_title(f"({letter}) $\\sigma_p$ = {sigma:g} px (all converged: {' / '.join(counts)})")
    _axes(ax, "iteration j", "MSD (dB re 1 px$^2$)")


def _poc_panel(ax, scenarios: dict, letter: str) -> None:
    """PoC (%) against sigma_p, one line style per scenario."""
    for style, view in zip(STYLES, scenarios.values(), strict=False):
        sigmas = [r["sigma_p"] for r in view["by_sigma_p"]]
        for m in _methods(view):
            _plot(ax, m, sigmas, [r["poc"][m] for r in view["by_sigma_p"]], style)
    view = next(iter(scenarios.values()))
    ax.set_title(
        f"({letter}) PoC, $j_{{max}}$ = {view['j_max']}, $T_{{MSD}}$ = {view['t_msd']:g} px$^2$"
    )
    _axes(ax, "$\\sigma_p$ (px)", "PoC (%)", percent=True)


def _draw_cumulative(scenarios: dict, plt):
    """Fig. 3: cumulative PoC vs iteration, one panel per scenario, one line style per sigma_p."""
    n = len(scenarios)
    fig, axes = plt.subplots(1, n, figsize=(5.6 * n, 5.0), squeeze=False, layout="constrained")
    captions = {"noise": "noisy images", "reference": "noisy images, distorted reference"}
    for k, (ax, (scenario, view)) in enumerate(zip(axes[0], scenarios.items(), strict=True)):
        for style, rec in zip(STYLES, view["by_sigma_p"], strict=False):
            for m, cum in rec["cumulative_poc"].items():
                _plot(ax, m, None, cum, style)
        ax.set_title(
            f"({chr(ord('a') + k)}) {captions.get(scenario, scenario)}, "
            f"$T_{{MSD}}$ = (1/{1 / math.sqrt(view['t_msd']):.3g} px)$^2$"
        )
        _axes(ax, "iteration j", "cumulative PoC (%)", percent=True)
    records = next(iter(scenarios.values()))["by_sigma_p"]
    styles = {
        f"$\\sigma_p$ = {r['sigma_p']:g} px": s for s, r in zip(STYLES, records, strict=False)
    }
    _legend(fig, _methods(next(iter(scenarios.values()))), styles)
    return fig


def _plot(ax, method: str, x, y, style: str) -> None:
    """One curve in the method's colour and marker (markers keep overlapping curves apart)."""
    y = np.asarray(y, dtype=float)
    x = np.arange(len(y)) if x is None else x
    every = max(1, len(y) // 8)
    marker, size, order = MARKERS.get(method, OTHER_MARKER)
    ax.plot(
        x,
        y,
        style,
        color=COLOURS.get(method),
        marker=marker,
        markevery=every,
        ms=size,
        mfc="none",
        lw=1.4,
        zorder=2 + order,
    )


def _axes(ax, xlabel: str, ylabel: str, percent: bool = False) -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if percent:
        ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)


def _methods(view: dict) -> list[str]:
    return list(view["by_sigma_p"][0]["poc"])


def _record_at(view: dict, sigma: float) -> dict:
    return next(r for r in view["by_sigma_p"] if r["sigma_p"] == sigma)


def _legend(fig, methods, styles: dict) -> None:
    """One legend below the panels: the methods' colours, and the line styles if several."""
    from matplotlib.lines import Line2D

    handles = [
        Line2D(
            [],
            [],
            color=COLOURS.get(m),
            marker=MARKERS.get(m, OTHER_MARKER)[0],
            mfc="none",
            lw=1.4,
            label=_label(m),
        )
        for m in methods
    ]
    if len(styles) > 1:
        handles += [Line2D([], [], color="grey", ls=s, label=name) for name, s in styles.items()]
    fig.legend(handles=handles, loc="outside lower center", ncols=len(handles), fontsize=9)


# ----------------------------------------------------------------------------- command
def settings_from_args(args) -> Settings:
    """:class:`Settings` from the parsed ``ecc-jax paper`` arguments (``--quick`` fills gaps)."""
    quick = QUICK if args.quick else {}

    def pick(name, default):
        value = getattr(args, name)
        return value if value is not None else quick.get(name, default)

    return Settings(
        trials=pick("trials", 5000),
        sigma_p=tuple(pick("sigma_p", DEFAULT_SIGMAS)),
        methods=tuple(args.methods),
        experiments=tuple(args.experiments),
        j_max=pick("j_max", 15),
        j_cumulative=pick("j_cumulative", 100),
        seed=args.seed,
    )


def load_image(path: str | None) -> tuple[np.ndarray, str]:
    """(grey image 0..255 as float64, name): ``skimage.data.camera()`` or the file at ``path``."""
    from .cli import _grey, read_image  # the command's reader: CliError on unreadable files

    if path is None:
        from skimage import data

        return data.camera().astype(np.float64), DEFAULT_IMAGE
    img = read_image(path)
    grey = _grey(img).astype(np.float64)
    if img.dtype.kind in "iu":
        grey *= 255.0 / np.iinfo(img.dtype).max
    elif img.dtype.kind == "b" or grey.max() <= 1.0:
        grey *= 255.0
    return grey, os.path.basename(path)


def run_command(args) -> int:
    """The ``paper`` command: run, write results.json, CSVs and PNGs, print the summary."""
    from .cli import CliError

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
    results = metadata(settings, name, image.shape)
    print(_header(settings, results), flush=True)
    results.update(run_experiments(image, settings, progress=not args.no_progress))
    results["total_time_s"] = round(time.perf_counter() - start, 3)
    try:
        written = _write_all(results, args.out)
    except OSError as err:
        raise CliError(f"cannot write the results into {args.out!r}: {err}") from None
    print(summary_table(results))
    print("wrote " + ", ".join(written))
    print(f"total time {results['total_time_s']:.1f} s")
    return 0


def _write_all(results: dict, out: str) -> list[str]:
    path = os.path.join(out, "results.json")
    write_json(results, path)
    return [path, *write_csvs(results, out), *draw_figures(results, out)]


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
