"""The paper's figures, drawn from the JSON-able results alone (so ``results.json`` can be
redrawn): Figs. 1 and 2 (MSD panels and PoC against sigma_p), Fig. 3 (cumulative PoC)."""

from __future__ import annotations

import math
import os

import numpy as np

from .outputs import label
from .runner import DEFAULT_IMAGE, Settings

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
            label=label(m),
        )
        for m in methods
    ]
    if len(styles) > 1:
        handles += [Line2D([], [], color="grey", ls=s, label=name) for name, s in styles.items()]
    fig.legend(handles=handles, loc="outside lower center", ncols=len(handles), fontsize=9)
