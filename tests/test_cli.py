"""The ``ecc-jax`` command line, called in-process through ``main([...])``.

All align cases share one template size and motion so that the compiled core is reused.
"""

import json
import re
import shutil
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
from skimage import data, io, transform

import ecc_jax as ej
from ecc_jax import cli, synthetic
from ecc_jax.cli import demo, rule
from ecc_jax.cli import stack as stack_command
from ecc_jax.io import grey, to_dtype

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
    return to_dtype(template, source.dtype), to_dtype(image, source.dtype)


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
    return float(ej.corner_error(true_warp, np.array(record["warp"]), (SIZE, SIZE)))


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
    stds = re.search(r"corner std \(predicted from the noise\) ([0-9. ]+) px", stdout).group(1)
    assert all(0 < float(v) < 0.1 for v in stds.split())
    picture = io.imread(out)
    n = synthetic.DEMO_SIZE
    assert picture.dtype == np.uint8
    assert picture.shape == (demo.LABEL_HEIGHT + n, 5 * n + 4 * demo.PANEL_GAP)
    # the |difference| after alignment is much darker than before
    body = picture[demo.LABEL_HEIGHT :]
    before = body[:, 3 * (n + demo.PANEL_GAP) : 3 * (n + demo.PANEL_GAP) + n]
    after = body[:, 4 * (n + demo.PANEL_GAP) :]
    assert after.mean() < 0.3 * before.mean()


def test_demo_residual_removes_gain_and_bias():
    template, image, true_warp = synthetic.demo_pair(0)
    valid = np.ones(template.shape, dtype=bool)
    relit = 0.8 * template + 20.0  # the demo's re-lighting alone is no residual
    assert demo.gain_bias_residual(template, relit, valid).max() < 1e-3
    aligned = np.asarray(ej.warp_image(image, true_warp, template.shape))
    valid[:8], valid[-8:], valid[:, :8], valid[:, -8:] = False, False, False, False
    after = demo.gain_bias_residual(template, aligned, valid)
    before = demo.gain_bias_residual(template, image, np.ones_like(valid))
    noise = 3.0 / 0.8 * np.sqrt(2 / np.pi)  # mean |noise| of the image, in template units
    assert after[valid].mean() < min(2 * noise, 0.3 * before.mean())
    assert np.all(after[~valid] == 0)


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
    assert np.shape(record["covariance"]) == (6, 6) and len(record["corner_std"]) == 4
    assert all(0 < v < 0.1 for v in record["corner_std"])
    aligned = io.imread(out)
    assert aligned.dtype == np.uint8 and aligned.shape == (SIZE, SIZE)
    assert "CONVERGED" in capsys.readouterr().out

    # the written warp is a valid --init: already converged (at single scale, on the images
    # it was found on, record["blur_sigma"]; a pyramid's blurred levels would move it first)
    init = tmp_path / "init.json"
    init.write_text(json.dumps(record))
    options = ("--init", str(init), "--levels", "1", "--blur-sigma", str(record["blur_sigma"]))
    code, _, again = run_align(tmp_path, t_path, i_path, *options)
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


@pytest.mark.slow  # colour alignment itself is covered, faster, by test_methods.py
def test_align_colour(tmp_path):
    source = data.astronaut()[100 : 100 + SIZE + 2 * OFFSET, 150 : 150 + SIZE + 2 * OFFSET]
    template, image = make_pair(source, AFFINE)
    t_path, i_path = save_pair(tmp_path, template, image, "png")
    code, out, record = run_align(tmp_path, t_path, i_path)
    assert code == 0 and corner_error(record, AFFINE) < 0.1
    assert io.imread(out).shape == (SIZE, SIZE, 3)

    # grey template, colour image: aligned in grey, the colour image is warped
    grey_path = tmp_path / "grey.png"
    io.imsave(grey_path, to_dtype(grey(template), np.uint8), check_contrast=False)
    code, out, record = run_align(tmp_path, str(grey_path), i_path)
    assert code == 0 and corner_error(record, AFFINE) < 0.2
    assert io.imread(out).shape == (SIZE, SIZE, 3)


@pytest.mark.parametrize(
    "init",
    [
        "[[1, 0, 2], [0, 1, -2]]",
        "[[1, 0, 2], [0, 1, -2], [0, 0, 1]]",
        '{"warp": [[1, 0, 2], [0, 1, -2]]}',
    ],
)
def test_inline_json_init(tmp_path, init):
    template, image = make_pair(camera_source(), AFFINE)
    t_path, i_path = save_pair(tmp_path, template, image, "png")
    code, _, record = run_align(tmp_path, t_path, i_path, "--init", init)
    assert code == 0 and corner_error(record, AFFINE) < 0.1


CROP_AT = (118, 103)  # (x, y) of the 200x200 crop in the 512x512 camera image


@pytest.fixture(scope="module")
def crop_in_camera(tmp_path_factory):
    """(template path, image path): a 200x200 crop of camera and the whole 512x512 image."""
    folder = tmp_path_factory.mktemp("crop")
    x, y = CROP_AT
    camera = data.camera()
    io.imsave(folder / "template.png", camera[y : y + 200, x : x + 200], check_contrast=False)
    io.imsave(folder / "image.png", camera, check_contrast=False)
    return str(folder / "template.png"), str(folder / "image.png")


@pytest.mark.parametrize(
    "extra",
    [
        pytest.param(["--init", "search"], id="search", marks=pytest.mark.slow),
        pytest.param([], id="default"),
    ],
)
def test_search_finds_a_crop(tmp_path, crop_in_camera, extra):
    code, out, record = run_align(tmp_path, *crop_in_camera, *extra)
    assert code == 0 and record["status"] == "CONVERGED"
    warp = np.array(record["warp"])
    np.testing.assert_allclose(warp[:2, 2], CROP_AT, atol=0.05)
    np.testing.assert_allclose(warp[:2, :2], np.eye(2), atol=1e-3)
    assert io.imread(out).shape == (200, 200)


def test_help_documents_the_default_search_and_the_rule(capsys):
    assert cli.main(["align", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "'search' when the template is smaller than the image" in text
    assert f"MAX_ITERS with rho >= {rule.RHO_MIN}" in text


@pytest.mark.slow
def test_masks_from_files(tmp_path, capsys):
    template, image = make_pair(camera_source(), AFFINE)
    image[:24, :24] = 255  # a glare the image mask hides
    t_path, i_path = save_pair(tmp_path, template, image, "png")
    image_mask = np.full((SIZE, SIZE), 255, dtype=np.uint8)
    image_mask[:32, :32] = 0
    template_mask = np.zeros((SIZE, SIZE, 3), dtype=np.uint8)
    template_mask[4:-4, 4:-4, 2] = 1  # colour: any non-zero grey level is valid
    io.imsave(tmp_path / "image_mask.png", image_mask, check_contrast=False)
    io.imsave(tmp_path / "template_mask.png", template_mask, check_contrast=False)
    masks = ["--template-mask", str(tmp_path / "template_mask.png")]
    masks += ["--image-mask", str(tmp_path / "image_mask.png")]
    code, _, record = run_align(tmp_path, t_path, i_path, *masks)
    assert code == 0 and corner_error(record, AFFINE) < 0.1

    io.imsave(tmp_path / "small.png", image_mask[:50], check_contrast=False)
    code, _, _ = run_align(tmp_path, t_path, i_path, "--image-mask", str(tmp_path / "small.png"))
    assert code == 2
    err = capsys.readouterr().err
    assert "--image-mask" in err and "small.png" in err and "96x50" in err


# ----------------------------------------------------------------------------- success rule
def outcome(status, rho=0.99, warp=None, iterations=50):
    """A stand-in for an Alignment (what rule.verdict reads)."""
    warp = np.eye(3) if warp is None else warp
    return types.SimpleNamespace(status=status, rho=rho, iterations=iterations, warp=warp)


def scaled(factor, centre=49.5):
    """A scaling by ``factor`` about (centre, centre): the template centre stays put."""
    shift = (1 - factor) * centre
    return np.array([[factor, 0.0, shift], [0.0, factor, shift], [0.0, 0.0, 1.0]])


STRETCH = np.array([[2.5, 0.0, -74.25], [0.0, 0.5, 24.75], [0.0, 0.0, 1.0]])  # centre fixed
SHIFTED = np.array([[1.0, 0.0, 150.0], [0.0, 1.0, 20.0], [0.0, 0.0, 1.0]])
MIRRORED = np.array([[-1.0, 0.0, 99.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])  # centre fixed


@pytest.mark.parametrize(
    "result, init, reason",
    [
        (outcome(ej.Status.CONVERGED), None, ""),
        (outcome(ej.Status.MAX_ITERS, rho=0.6), None, ""),
        (
            outcome(ej.Status.MAX_ITERS, rho=0.28),
            None,
            "did not converge in 50 iterations and rho 0.28 < 0.5",
        ),
        (outcome(ej.Status.MAX_ITERS, rho=float("nan")), None, "rho nan < 0.5"),
        (outcome(ej.Status.CONVERGED, warp=scaled(1.9)), None, ""),
        (outcome(ej.Status.CONVERGED, warp=scaled(2.1)), None, "area by a factor of 4.41"),
        (outcome(ej.Status.MAX_ITERS, warp=scaled(0.4)), None, "area by a factor of 0.16 "),
        (outcome(ej.Status.CONVERGED, warp=scaled(3.0)), scaled(2.9), ""),  # relative to init
        (
            outcome(ej.Status.CONVERGED, warp=STRETCH),
            None,
            "stretches one direction 5 times",
        ),
        (outcome(ej.Status.CONVERGED, warp=MIRRORED), None, "mirrors the template (its area's"),
        (outcome(ej.Status.CONVERGED, warp=MIRRORED), MIRRORED, ""),  # relative to init
        (
            outcome(ej.Status.CONVERGED, warp=SHIFTED),
            None,
            "maps the template centre to (199.5, 69.5), outside the 100x80 image",
        ),
        (
            outcome(ej.Status.CONVERGED, warp=np.array([[1, 0, 0], [0, 1, 0], [-0.1, 0, 1]])),
            None,
            "to infinity",
        ),
        (outcome(ej.Status.NO_OVERLAP), None, "status NO_OVERLAP"),
        (outcome(ej.Status.DEGENERATE), None, "status DEGENERATE"),
        (outcome(ej.Status.NONFINITE), None, "status NONFINITE"),
    ],
)
def test_verdict(result, init, reason):
    ok, why = rule.verdict(result, (100, 100), (80, 100), init)
    assert ok == (reason == "")
    assert reason in why and (why == "") == ok


def test_rule_failure_exits_1(tmp_path, crop_in_camera, capsys):
    """The issue's case: the crop from the identity, no search, is not a success."""
    code, out, record = run_align(tmp_path, *crop_in_camera, "--init", "[[1, 0, 0], [0, 1, 0]]")
    assert code == 1 and not out.exists()
    result = outcome(
        ej.Status[record["status"]],
        record["rho"] or np.nan,
        np.array(record["warp"]),
        record["iterations"],
    )
    ok, reason = rule.verdict(result, (200, 200), (512, 512))
    err = capsys.readouterr().err
    assert not ok and f"alignment failed: {reason}" in err and "--init search" in err


def test_good_max_iters_exits_0(tmp_path, capsys):
    template, image = make_pair(camera_source(), AFFINE)
    t_path, i_path = save_pair(tmp_path, template, image, "png")
    code, out, record = run_align(tmp_path, t_path, i_path, "--tol", "0")  # never converges
    assert code == 0 and record["status"] == "MAX_ITERS" and record["rho"] > 0.99
    assert out.exists() and corner_error(record, AFFINE) < 0.1


def test_stack_counts_rule_failures(tmp_path, capsys):
    camera = data.camera()
    frames = [camera[200:248, 200:248], camera[201:249, 202:250], camera[199:247, 201:249]]
    frames.insert(2, np.random.default_rng(0).integers(0, 256, (48, 48), dtype=np.uint8))
    (tmp_path / "in").mkdir()
    for k, frame in enumerate(frames):
        io.imsave(tmp_path / "in" / f"f{k}.png", frame, check_contrast=False)
    options = ["--motion", "translation", "--tol", "0", "--max-iters", "10", "--no-progress"]
    code = cli.main(["stack", str(tmp_path / "in"), "--out", str(tmp_path / "out"), *options])
    captured = capsys.readouterr()
    assert code == 1 and "1 of 4 frames failed" in captured.err
    assert "4 MAX_ITERS; 1 failed" in captured.out
    assert re.search(
        r"\n  2: did not converge in 10 iterations and rho -?[0-9.]+ < 0.5", captured.out
    )
    assert len(list((tmp_path / "out").glob("frame_*.png"))) == 4  # the failed frame is kept


def test_stack_summary_lists_status_and_rule_failures():
    statuses = [ej.Status.CONVERGED, ej.Status.MAX_ITERS, ej.Status.DEGENERATE, ej.Status.MAX_ITERS]
    res = ej.StackAlignment(
        warps=np.stack([np.eye(3), np.eye(3), np.eye(3), scaled(3.0, centre=19.5)]),
        rho=np.array([0.99, 0.2, np.nan, 0.9]),
        status=np.array(statuses, dtype=np.int32),
        iterations=np.array([5, 50, 2, 50], dtype=np.int32),
        settings={"on_failure": "last", "frame_shape": [40, 40]},
    )
    reasons = {
        k: why for k, (ok, why) in enumerate(stack_command.frame_verdicts(res, (40, 40))) if not ok
    }
    assert sorted(reasons) == [1, 2, 3]
    summary = stack_command.stack_summary(res, reasons, "out", "out/warps.csv")
    assert "1 CONVERGED, 2 MAX_ITERS, 1 DEGENERATE; 3 failed" in summary
    assert "  2: no well-defined update (status DEGENERATE)" in summary
    assert "; kept with the last warp" in summary.splitlines()[3]
    assert "area by a factor of 9" in summary.splitlines()[4]


# ----------------------------------------------------------------------------- unreadable files
@pytest.mark.parametrize(
    "make, reason",
    [
        (lambda p: None, "file not found"),
        (lambda p: p.write_text("this is not an image"), "not an image file (unknown format)"),
        (lambda p: p.write_bytes(b""), "the file is empty"),
        (lambda p: p.mkdir(), "it is a folder, not a file"),
        (lambda p: p.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 20), "damaged PNG file"),
    ],
    ids=["missing", "text", "empty", "folder", "truncated"],
)
@pytest.mark.parametrize("role", ["template", "image", "mask"])
def test_unreadable_files(tmp_path, capsys, make, reason, role):
    good = tmp_path / "good.png"
    io.imsave(good, camera_source())
    bad = tmp_path / "bad.png"
    make(bad)
    argv = {
        "template": [str(bad), str(good)],
        "image": [str(good), str(bad)],
        "mask": [str(good), str(good), "--image-mask", str(bad)],
    }[role]
    assert cli.main(["align", *argv]) == 2
    err = capsys.readouterr().err
    assert f"cannot read image {str(bad)!r}: {reason}" in err and "Traceback" not in err


def test_permission_denied(tmp_path, capsys, monkeypatch):
    good = tmp_path / "good.png"
    io.imsave(good, camera_source())
    locked = str(tmp_path / "locked.png")
    shutil.copy(good, locked)
    real_open = open

    def no_access(path, *args, **kwargs):  # root ignores chmod, so refuse it here
        if str(path) == locked:
            raise PermissionError(13, "Permission denied", locked)
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr("builtins.open", no_access)
    assert cli.main(["align", str(good), locked]) == 2
    assert f"cannot read image {locked!r}: permission denied" in capsys.readouterr().err


# ----------------------------------------------------------------------------- bad init, failures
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


@pytest.mark.parametrize("init", ["[[1, 0, 2], [0, 1]", "[[1, 0], [0, 1]]", "identity"])
def test_bad_inline_init(tmp_path, capsys, init):
    good = tmp_path / "good.png"
    io.imsave(good, camera_source())
    assert cli.main(["align", str(good), str(good), "--init", init]) == 2
    err = capsys.readouterr().err
    assert "--init" in err and "Traceback" not in err


def test_failed_alignment_exits_1(tmp_path, capsys):
    _, image = make_pair(camera_source(), AFFINE)
    flat = np.full((SIZE, SIZE), 128, dtype=np.uint8)
    t_path, i_path = save_pair(tmp_path, flat, image, "png")
    code, out, record = run_align(tmp_path, t_path, i_path)
    assert code == 1
    assert record["status"] not in ("CONVERGED", "MAX_ITERS")
    assert not out.exists()  # no aligned image for a failed alignment
    assert "alignment failed" in capsys.readouterr().err
