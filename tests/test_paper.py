"""``ecc-jax paper``: the Sec. IV experiments end to end, on a tiny budget.

One small image crop, three realisations and a few iterations keep the compiled shapes few;
the repeated runs reuse the compiled code of the first.
"""

import csv
import json

import jax
import numpy as np
import pytest
from skimage import data, io

from ecc_jax import cli, experiments, paper
from ecc_jax.paper import runner

METHODS = ["fa-ecc", "ic-ecc"]
SIGMAS = ["2", "6", "10"]
TINY = ["--quick", "--trials", "3", "--j-max", "3", "--j-cumulative", "5", "--no-progress"]
TIMING_KEYS = ("wall_time_s", "run_wall_time_s", "total_time_s")


@pytest.fixture(scope="module")
def image_path(tmp_path_factory):
    """A 140x140 crop of camera: room for the 100x100 target area, cheap noise."""
    path = tmp_path_factory.mktemp("paper") / "crop.png"
    io.imsave(path, data.camera()[180:320, 180:320], check_contrast=False)
    return str(path)


def run_paper(out, image_path, *extra):
    args = ["paper", "--out", str(out), "--image", image_path, "--methods", *METHODS]
    return cli.main([*args, *TINY, "--sigma-p", *SIGMAS, *extra])


@pytest.fixture(scope="module")
def first_run(tmp_path_factory, image_path):
    out = tmp_path_factory.mktemp("first")
    assert run_paper(out, image_path) == 0
    return out


def without_timings(x):
    """``x`` with the wall times removed (everything else must be reproducible)."""
    if isinstance(x, dict):
        return {k: without_timings(v) for k, v in x.items() if k not in TIMING_KEYS}
    if isinstance(x, list):
        return [without_timings(v) for v in x]
    return x


# ----------------------------------------------------------------------------- end to end
def test_writes_figures(first_run):
    for name in paper.FIGURES.values():
        path = first_run / name
        assert path.stat().st_size > 20_000
        picture = io.imread(path)
        assert picture.ndim == 3 and min(picture.shape[:2]) > 300
        assert picture[..., :3].std() > 10  # not blank


def test_results_json(first_run, image_path):
    results = json.loads((first_run / "results.json").read_text())
    assert set(results) >= {"settings", "image", "versions", "experiments", "runs"}
    assert results["settings"]["trials"] == 3 and results["settings"]["methods"] == METHODS
    assert results["image"]["name"] == "crop.png"
    assert results["versions"]["jax"] and results["total_time_s"] > 0
    assert set(results["experiments"]) == set(paper.EXPERIMENTS)
    scenarios = {k: set(v["scenarios"]) for k, v in results["experiments"].items()}
    assert scenarios == {
        "noise": {"noise"},
        "photometric": {"reference", "warped"},
        "cumulative": {"noise", "reference"},
    }
    for experiment in results["experiments"].values():
        for view in experiment["scenarios"].values():
            assert [r["sigma_p"] for r in view["by_sigma_p"]] == [2.0, 6.0, 10.0]
            for record in view["by_sigma_p"]:
                check_record(record, view["j_max"])
    # Fig. 3(a) reads the realisations of Fig. 1: one run per scenario and sigma_p
    runs = {(r["scenario"], r["sigma_p"]): r["j_max"] for r in results["runs"]}
    assert len(runs) == len(results["runs"]) == 9
    assert runs["noise", 2.0] == 5 and runs["warped", 2.0] == 3


def check_record(record, j_max):
    assert set(record["poc"]) == set(METHODS)
    for m in METHODS:
        assert 0 <= record["poc"][m] <= 100
        assert len(record["msd_db"][m]) == len(record["cumulative_poc"][m]) == j_max + 1
        assert all(0 <= c <= 100 for c in record["cumulative_poc"][m])
    assert 0 <= record["n_all_converged"] <= 3


def test_csvs(first_run):
    with open(first_run / "poc.csv") as f:
        poc = list(csv.DictReader(f))
    assert len(poc) == (3 + 2 * 3 + 2 * 3) * len(METHODS)  # views x sigma_p x methods
    assert {row["method"] for row in poc} == set(METHODS)
    assert all(0 <= float(row["poc"]) <= 100 for row in poc)
    with open(first_run / "msd.csv") as f:
        msd = list(csv.DictReader(f))
    assert {"experiment", "scenario", "sigma_p", "method", "j", "msd_db"} <= set(msd[0])
    assert max(int(row["j"]) for row in msd) == 5


def test_same_seed_same_numbers(first_run, image_path, tmp_path, capsys):
    assert run_paper(tmp_path, image_path) == 0
    stdout = capsys.readouterr().out
    assert "PoC" in stdout and "total time" in stdout
    first = json.loads((first_run / "results.json").read_text())
    again = json.loads((tmp_path / "results.json").read_text())
    assert without_timings(first) == without_timings(again)
    assert (first_run / "poc.csv").read_text() == (tmp_path / "poc.csv").read_text()


def test_one_experiment_other_seed(first_run, image_path, tmp_path):
    code = run_paper(tmp_path, image_path, "--experiments", "noise", "--seed", "1")
    assert code == 0
    assert not (tmp_path / paper.FIGURES["cumulative"]).exists()
    other = json.loads((tmp_path / "results.json").read_text())["experiments"]["noise"]
    first = json.loads((first_run / "results.json").read_text())["experiments"]["noise"]
    assert without_timings(other) != without_timings(first)


def test_realisations_depend_on_sigma_p_alone(first_run, image_path, tmp_path):
    """Fig. 1's sigma_p = 6 alone, 3 iterations: the numbers of the first run (all sigma_p,
    5 iterations of which Fig. 1 read 3)."""
    assert run_paper(tmp_path, image_path, "--experiments", "noise", "--sigma-p", "6") == 0

    def record(out):
        results = json.loads((out / "results.json").read_text())
        view = results["experiments"]["noise"]["scenarios"]["noise"]
        return next(r for r in view["by_sigma_p"] if r["sigma_p"] == 6.0)

    alone, first = record(tmp_path), record(first_run)
    assert alone["poc"] == first["poc"] and alone["n_all_converged"] == first["n_all_converged"]
    for m in METHODS:
        msd = [np.array(r["msd_db"][m], dtype=float) for r in (alone, first)]  # None -> NaN
        np.testing.assert_allclose(*msd, atol=1e-9)


@pytest.mark.slow
def test_chunks_cover_all_trials():
    """Three realisations in chunks of 2 and 1: the PoC and the all-converged count are
    those of the errors of both chunks, drawn and aligned here, against T_MSD."""
    image = data.camera()[180:320, 180:320].astype(np.float64)
    settings = paper.Settings(
        trials=3, sigma_p=(2.0,), methods=("fa-ecc",), experiments=("noise",), j_max=3, chunk=2
    )
    assert paper.chunk_sizes(3, 2) == [2, 1]
    record = paper.run_experiments(image, settings, progress=False)
    (result,) = record["experiments"]["noise"]["scenarios"]["noise"]["by_sigma_p"]
    run = ("noise", 2.0)
    key = runner.run_key(settings.seed, *run)
    chunks = [
        experiments.errors(
            runner.draw_pairs(jax.random.fold_in(key, c), image, n, settings, run), "fa-ecc", 3
        )
        for c, n in enumerate([2, 1])
    ]
    e = np.concatenate([np.asarray(chunk) for chunk in chunks])
    assert e.shape == (3, 4)
    converged = int(np.sum(e[:, -1] <= settings.t_msd))
    assert result["poc"]["fa-ecc"] == pytest.approx(100 * converged / 3)
    assert result["n_all_converged"] == converged
    assert result["cumulative_poc"]["fa-ecc"][-1] == pytest.approx(100 * converged / 3)


# ----------------------------------------------------------------------------- plan, options
def test_views_and_runs():
    settings = paper.Settings(sigma_p=(12, 2, 6, 6), j_max=15, j_cumulative=100)
    assert settings.sigma_p == (2.0, 6.0, 12.0) and settings.panel_sigmas == (2.0, 6.0)
    needed = paper.runs_needed(paper.views(settings))
    assert needed["noise", 2.0] == 100 and needed["noise", 12.0] == 15
    assert needed["warped", 6.0] == 15 and ("warped", 12.0) in needed
    assert paper.Settings(sigma_p=(3, 5, 7, 9)).panel_sigmas == (3.0, 7.0, 9.0)
    with pytest.raises(ValueError, match="trials"):
        paper.Settings(trials=0)


def test_help_names_the_image(capsys):
    assert cli.main(["paper", "--help"]) == 0
    out = capsys.readouterr().out
    assert "Takeo" in out and "camera" in out and "--sigma-p" in out


def test_bad_method_exits_2(tmp_path, capsys):
    assert cli.main(["paper", "--methods", "fa-ecc", "bogus", "--out", str(tmp_path)]) == 2
    assert "bogus" in capsys.readouterr().err


def test_missing_image_exits_2(tmp_path, capsys):
    missing = tmp_path / "nowhere.png"
    assert cli.main(["paper", "--image", str(missing), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "nowhere.png" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_bad_values_exit_2(image_path, tmp_path, capsys):
    assert cli.main(["paper", "--image", image_path, "--trials", "0", "--out", str(tmp_path)]) == 2
    assert "trials" in capsys.readouterr().err
    small = tmp_path / "small.png"
    io.imsave(small, data.camera()[:64, :64], check_contrast=False)
    assert cli.main(["paper", "--image", str(small), "--out", str(tmp_path)]) == 2
    assert "smaller" in capsys.readouterr().err
