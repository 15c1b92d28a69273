"""The outputs of the paper's simulations besides the figures: ``results.json`` (with the
run's settings and versions), ``poc.csv``, ``msd.csv`` and the printed summary table."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import platform

import jax
import jax.numpy as jnp
import numpy as np

from .runner import CROP_SIGMA, DEFAULT_IMAGE, IMAGE_NOTE, T_CUMULATIVE, Settings

LABELS = {"fa-ecc": "FA-ECC", "ic-ecc": "IC-ECC", "fa-lk": "FA-LK", "sic": "SIC"}


def metadata(settings: Settings, image_name: str, image_shape) -> dict:
    """Settings, image and versions for ``results.json``."""
    import matplotlib

    from .. import __version__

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
            lines.append("  sigma_p " + "".join(f"{label(m):>17}" for m in methods) + "   n_all")
            for rec in view["by_sigma_p"]:
                cells = "".join(
                    f"{rec['poc'][m]:>8.1f} / {_db(rec['msd_floor_db'][m]):>6}" for m in methods
                )
                lines.append(f"  {rec['sigma_p']:>7g} {cells}   {rec['n_all_converged']}")
    return "\n".join(lines)


def _db(x: float | None) -> str:
    return "-" if x is None else f"{x:.1f}"


def label(method: str) -> str:
    """The method's name in the paper (FA-ECC, ...), or as given."""
    return LABELS.get(method, method)
