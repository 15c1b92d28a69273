"""The runner of the paper's simulations: what to run (:class:`Settings`, :func:`views`),
and running it (:func:`run_experiments`) into JSON-able results.

See :mod:`ecc_jax.paper` for the experiments and how the realisations are drawn.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from typing import NamedTuple

import jax
import numpy as np

from ..experiments import default_margin, errors, make_pairs, summarize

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
    """How many (chunk, method) alignments run at once: on the CPU one per core this process
    may use (each alignment runs its pairs one after another on one core), else 1 (an
    accelerator runs a chunk's pairs in parallel itself)."""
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
