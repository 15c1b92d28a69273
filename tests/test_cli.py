"""The ``ecc-jax`` command line, called in-process through ``main([...])``.

All align cases share one template size and motion so that the compiled core is reused.
"""

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from skimage import data, io, transform

import ecc_jax as ej
from ecc_jax import cli

SIZE = 96
OFFSET = 16  # margin of the source around the template
AFFINE = np.array([[1.01, -0.02, 2.4], [0.015, 0.99, -1.7], [0.0, 0.0, 1.0]])
TRANSLATION = np.array([[1.0, 0.0, -2.6], [0.0, 1.0, 1.3], [0.0, 0.0, 1.0]])


def make_pair(source: np.ndarray, true_warp: np.ndarray):
    """(template, image) in the source's dtype with ``image(W @ x) = template(x)``."""
    src = source.astype(np.float64)
    o = OFFSET
    template = src[o : o + SIZE, o : o + SIZE]
    shift = np.array([[1.0, 0.0, o], [0.0, 1.0, o], [0.0, 0.0, 1.0]])
    pull = transform.AffineTransform(matrix=shift @ np.linalg.inv(true_warp))
    image = transform.warp(src, pull, output_shape=(SIZE, SIZE), order=1, preserve_range=True)
    cast = cli._to_dtype
    return cast(template, source.dtype), cast(image, source.dtype)


def camera_source() -> np.ndarray:
    return data.camera()[200 : 200 + SIZE + 2 * OFFSET, 200 : 200 + SIZE + 2 * OFFSET]


def save_pair(tmp_path: Path, template, image, ext: str):
    t_path, i_path = tmp_path / f"template.{ext}", tmp_path / f"image.{ext}"
    io.imsave(t_path, template, check_contrast=False)
    io.imsave(i_path, image, check_contrast=False)
    return str(t_path), str(i_path)


def run_align(tmp_path, t_path, i_path, *extra):
    out, warp_out = tmp_path / "aligned.png", tmp_path / "warp.json"
    if str(t_path).endswith(".tif"):
        out = tmp_path / "aligned.tif"
    args = ["align", t_path, i_path, "--out", str(out), "--warp-out", str(warp_out), *extra]
    code = cli.main(args)
    record = json.loads(warp_out.read_text()) if warp_out.exists() else None
    return code, out, record


def corner_error(record, true_warp) -> float:
    return cli.corner_error(true_warp, np.array(record["warp"]), (SIZE, SIZE))


# ----------------------------------------------------------------------------- basics
def test_version(capsys):
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"ecc-jax {ej.__version__}"


def test_usage_error_exits_2(capsys):
    assert cli.main(["align", "a.png", "b.png", "--motion", "shear"]) == 2
    assert "invalid choice" in capsys.readouterr().err
    assert cli.main([]) == 2


def test_console_script_help():
    script = Path(sys.executable).with_name("ecc-jax")
    command = [str(script)] if script.exists() else [shutil.which("ecc-jax")]
    if command[0] is None:
        pytest.skip("ecc-jax console script is not installed")
    done = subprocess.run([*command, "--help"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "demo" in done.stdout and "align" in done.stdout


# ----------------------------------------------------------------------------- demo
def test_demo(tmp_path, capsys):
    out = tmp_path / "demo.png"
    assert cli.main(["demo", "--out", str(out), "--seed", "1"]) == 0
    stdout = capsys.readouterr().out
    assert "CONVERGED" in stdout
    error = float(re.search(r"corner error ([0-9.]+) px", stdout).group(1))
    assert error < 0.1
    picture = io.imread(out)
    n = cli.DEMO_SIZE
    assert picture.dtype == np.uint8
    assert picture.shape == (cli.LABEL_HEIGHT + n, 5 * n + 4 * cli.PANEL_GAP)
    # the |difference| after alignment is much darker than before
    body = picture[cli.LABEL_HEIGHT :]
    before = body[:, 3 * (n + cli.PANEL_GAP) : 3 * (n + cli.PANEL_GAP) + n]
    after = body[:, 4 * (n + cli.PANEL_GAP) :]
    assert after.mean() < 0.5 * before.mean()


# ----------------------------------------------------------------------------- align
def test_align_png_uint8(tmp_path, capsys):
    template, image = make_pair(camera_source(), AFFINE)
    t_path, i_path = save_pair(tmp_path, template, image, "png")
    code, out, record = run_align(tmp_path, t_path, i_path)
    assert code == 0
    assert record["status"] == "CONVERGED" and record["motion"] == "affine"
    assert record["rho"] > 0.99 and record["iterations"] > 0
    assert np.shape(record["warp"]) == (3, 3)
    assert corner_error(record, AFFINE) < 0.1
    aligned = io.imread(out)
    assert aligned.dtype == np.uint8 and aligned.shape == (SIZE, SIZE)
    assert "CONVERGED" in capsys.readouterr().out

    # the written warp is a valid --init: already converged
    init = tmp_path / "init.json"
    init.write_text(json.dumps(record))
    code, _, again = run_align(tmp_path, t_path, i_path, "--init", str(init))
    assert code == 0 and again["iterations"] <= 2
    assert corner_error(again, AFFINE) < 0.1


def test_align_tiff_uint16_translation_init(tmp_path):
    template, image = make_pair((camera_source().astype(np.uint16) * 257), TRANSLATION)
    t_path, i_path = save_pair(tmp_path, template, image, "tif")
    init = tmp_path / "init.json"
    init.write_text(json.dumps([[1, 0, -2], [0, 1, 1]]))  # bare 2x3 list
    code, out, record = run_align(tmp_path, t_path, i_path, "--init", str(init))
    assert code == 0 and record["status"] == "CONVERGED"
    assert corner_error(record, TRANSLATION) < 0.1
    aligned = io.imread(out)
    assert aligned.dtype == np.uint16 and aligned.shape == (SIZE, SIZE)
    assert aligned.max() > 255  # range kept, not rescaled to 8 bits


def test_align_colour(tmp_path):
    source = data.astronaut()[100 : 100 + SIZE + 2 * OFFSET, 150 : 150 + SIZE + 2 * OFFSET]
    template, image = make_pair(source, AFFINE)
    t_path, i_path = save_pair(tmp_path, template, image, "png")
    code, out, record = run_align(tmp_path, t_path, i_path)
    assert code == 0 and corner_error(record, AFFINE) < 0.1
    assert io.imread(out).shape == (SIZE, SIZE, 3)

    # grey template, colour image: aligned in grey, the colour image is warped
    grey = tmp_path / "grey.png"
    io.imsave(grey, cli._to_dtype(cli._grey(template), np.uint8), check_contrast=False)
    code, out, record = run_align(tmp_path, str(grey), i_path)
    assert code == 0 and corner_error(record, AFFINE) < 0.2
    assert io.imread(out).shape == (SIZE, SIZE, 3)


# ----------------------------------------------------------------------------- failures
def test_missing_and_unreadable_files(tmp_path, capsys):
    good = tmp_path / "good.png"
    io.imsave(good, camera_source())
    missing = tmp_path / "missing.png"
    assert cli.main(["align", str(missing), str(good)]) == 2
    assert "missing.png" in capsys.readouterr().err

    garbage = tmp_path / "garbage.png"
    garbage.write_bytes(b"this is not a PNG")
    assert cli.main(["align", str(good), str(garbage)]) == 2
    err = capsys.readouterr().err
    assert "garbage.png" in err and "Traceback" not in err


@pytest.mark.parametrize(
    "content", ["{not json", '{"matrix": [[1, 0, 0]]}', "[[1, 0], [0, 1]]", '"identity"']
)
def test_bad_init_json(tmp_path, capsys, content):
    good = tmp_path / "good.png"
    io.imsave(good, camera_source())
    init = tmp_path / "init.json"
    init.write_text(content)
    assert cli.main(["align", str(good), str(good), "--init", str(init)]) == 2
    assert "init.json" in capsys.readouterr().err


def test_failed_alignment_exits_1(tmp_path, capsys):
    _, image = make_pair(camera_source(), AFFINE)
    flat = np.full((SIZE, SIZE), 128, dtype=np.uint8)
    t_path, i_path = save_pair(tmp_path, flat, image, "png")
    code, out, record = run_align(tmp_path, t_path, i_path)
    assert code == 1
    assert record["status"] not in ("CONVERGED", "MAX_ITERS")
    assert not out.exists()  # no aligned image for a failed alignment
    assert "alignment failed" in capsys.readouterr().err
