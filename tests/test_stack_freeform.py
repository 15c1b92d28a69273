"""``align_stack(freeform=...)``: every frame by its own B-spline field, tracked, resumable.

One stack (96 px, grid 3x3, chunks of 3, float64) serves every test, so the run compiles
once; it is :func:`ecc_jax.align_freeform_batch` frame by frame, its warps are the fields'
affine least-squares fits, and its CSVs resume to the bytes of an uninterrupted run.
"""

import numpy as np
import pytest
import tifffile

import ecc_jax as ej
from ecc_jax import cli
from ecc_jax.stack.freeform import FreeformStackAlignment, controls_of
from ecc_jax.synthetic import nonrigid_stack, shaky_stack

GRID = (3, 3)
STACK = dict(freeform=GRID, batch_size=3, progress=False)
INSIDE = np.s_[24:-24, 24:-24]  # a cell from the border: where the pixels pin the field


@pytest.fixture(scope="module")
def stack():
    frames, fields = nonrigid_stack(6, 96)
    return frames.astype(np.float64), fields


@pytest.fixture(scope="module")
def tracked(stack):
    return ej.align_stack(stack[0], **STACK)


def _fit(field):
    """numpy's least-squares affine warp of a dense field (h, w, 2)."""
    h, w = field.shape[:2]
    y, x = np.mgrid[0:h, 0:w].astype(float)
    points = np.stack([x.ravel(), y.ravel(), np.ones(h * w)], axis=1)
    mapped = (np.stack([x, y], axis=-1) + field).reshape(-1, 2)
    solution = np.linalg.lstsq(points, mapped, rcond=None)[0]
    return np.vstack([solution.T, [0.0, 0.0, 1.0]])


def test_each_frame_is_align_freeform_batch(stack):
    frames, _ = stack
    res = ej.align_stack(frames, track=False, **STACK)
    batch = ej.align_freeform_batch(frames[0], frames, grid=GRID)
    assert isinstance(res, FreeformStackAlignment) and res.control.shape == (6, 6, 6, 2)
    np.testing.assert_allclose(res.control, np.asarray(batch.control), atol=1e-9)
    np.testing.assert_array_equal(res.status, np.asarray(batch.status))
    np.testing.assert_array_equal(res.iterations, np.asarray(batch.iterations)[:, -1])
    np.testing.assert_allclose(res.rho, np.asarray(batch.rho), atol=1e-12)
    np.testing.assert_allclose(res.field(4), np.asarray(batch.field[4]), atol=1e-9)
    assert np.isnan(res.corner_std).all() and res.settings["freeform"]["shape"] == [96, 96]


def test_a_search_start_per_frame_is_align_freeform_batch_s(stack):
    frames, _ = stack
    res = ej.align_stack(frames[:3], init="search", track=False, **STACK)
    batch = ej.align_freeform_batch(frames[0], frames[:3], grid=GRID, init="search")
    np.testing.assert_allclose(res.control, np.asarray(batch.control), atol=1e-9)
    with pytest.raises(ValueError, match="track=False"):
        ej.align_stack(frames[:3], init="search", **STACK)


def test_warps_are_the_affine_fits_of_the_fields(tracked):
    for k in range(len(tracked)):
        np.testing.assert_allclose(tracked.warps[k], _fit(tracked.field(k)), atol=1e-9)
    # a rigid motion: the fits are near it (measured 0.13-0.28 px at the corners, where a
    # field is least pinned; rigid align_stack 0.02-0.07)
    frames, true = shaky_stack(6, 96, jitter=1.0, rotation=0.5)
    res = ej.align_stack(frames.astype(np.float64), **STACK)
    assert res.ok.all() and np.all(ej.corner_error(res.warps, true, (96, 96)) < 0.4)


def test_fields_are_accurate_on_a_nonrigid_stack(stack, tracked):
    _, true = stack
    assert tracked.ok.all()
    for k in range(len(tracked)):
        error = np.linalg.norm(tracked.field(k) - true[k], axis=-1)[INSIDE]
        assert np.sqrt(np.mean(error**2)) < 0.1, k  # px RMS


class StopRunError(Exception):
    pass


def _cut(path, lines: int, partial: int) -> None:
    """Keep the first ``lines`` lines, then ``partial`` characters of the next."""
    text = path.read_text().splitlines(keepends=True)
    path.write_text("".join(text[:lines]) + text[lines][:partial])


def test_csvs_are_written_read_back_and_resumed(tmp_path, stack, tracked):
    frames, _ = stack
    full = tmp_path / "full.csv"
    res = ej.align_stack(frames, out=full, **STACK)
    side = (tmp_path / "full.freeform.csv").read_text().splitlines()
    assert side[0].startswith("# ecc_jax.align_stack.freeform {") and len(side) == 2 + 6
    assert side[1].split(",")[:5] == ["frame", "c00_dx", "c00_dy", "c01_dx", "c01_dy"]
    assert side[1].split(",")[-1] == "c55_dy" and len(side[2].split(",")) == 1 + 6 * 6 * 2
    np.testing.assert_array_equal(res.control, tracked.control)
    np.testing.assert_array_equal(ej.StackAlignment.from_csv(full).warps, res.warps)

    def never(done, total):
        raise AssertionError("a complete run aligns nothing")

    again = ej.align_stack(frames, out=full, callback=never, **STACK)
    assert isinstance(again, FreeformStackAlignment)
    np.testing.assert_array_equal(again.control, res.control)  # read back exactly
    np.testing.assert_array_equal(again.warps, res.warps)

    # killed mid-run: the CSV 4 rows and half a row in, the side CSV a row and a half ahead
    part = tmp_path / "part.csv"
    part.write_bytes(full.read_bytes())
    (tmp_path / "part.freeform.csv").write_bytes((tmp_path / "full.freeform.csv").read_bytes())
    _cut(part, 2 + 4, 20)
    _cut(tmp_path / "part.freeform.csv", 2 + 5, 30)
    resumed = ej.align_stack(frames, out=part, **STACK)
    assert part.read_bytes() == full.read_bytes()
    assert (tmp_path / "part.freeform.csv").read_bytes() == (
        tmp_path / "full.freeform.csv"
    ).read_bytes()
    np.testing.assert_array_equal(resumed.control, res.control)

    with pytest.raises(ValueError, match="other settings"):
        ej.align_stack(frames, out=full, **{**STACK, "freeform": (2, 2)})
    (tmp_path / "full.freeform.csv").unlink()
    with pytest.raises(ValueError, match="missing"):
        ej.align_stack(frames, out=full, **STACK)


def test_bad_arguments_raise_naming_them(stack):
    frames = stack[0][:3]
    with pytest.raises(ValueError, match="patches and freeform"):
        ej.align_stack(frames, patches=(2, 2), **STACK)
    with pytest.raises(ValueError, match="size"):
        ej.align_stack(frames, **{**STACK, "freeform": {"grid": GRID, "size": 3}})
    with pytest.raises(ValueError, match="must look like"):
        ej.align_stack(frames, **{**STACK, "freeform": "3by3"})
    with pytest.raises(ValueError, match="max_iters"):
        ej.align_stack(frames, **{**STACK, "freeform": {"max_iters": -1}})
    with pytest.raises(ValueError, match="method"):
        ej.align_stack(frames, method="ic", **STACK)
    with pytest.raises(ValueError, match="motion"):
        ej.align_stack(frames, motion="euclidean", **STACK)
    with pytest.raises(ValueError, match="levels"):  # 4 levels of 96 px: too few per cell
        ej.align_stack(frames, **{**STACK, "freeform": {"levels": 4}})


def test_a_failed_frame_gets_its_fallback_warp_and_its_control(stack):
    frames = stack[0].copy()
    frames[4] = 7.0  # a constant frame
    res = ej.align_stack(frames, **STACK)
    assert res.failed.tolist() == [4]
    np.testing.assert_array_equal(res.warps[4], res.warps[3])  # on_failure="last"
    np.testing.assert_allclose(res.control[4], controls_of(res.warps[3:4], (96, 96), GRID)[0])
    y, x = np.mgrid[0:96, 0:96].astype(float)
    grid = np.stack([x, y], axis=-1)
    affine = grid @ res.warps[4][:2, :2].T + res.warps[4][:2, 2] - grid
    np.testing.assert_allclose(res.field(4), affine, atol=1e-9)


def test_warp_stack_and_the_running_mean(stack, tracked):
    frames, true = stack
    aligned = np.concatenate(list(ej.warp_stack(frames, tracked, batch_size=3)))
    np.testing.assert_allclose(aligned[5], ej.warp_field(frames[5], tracked.field(5)), atol=1e-9)
    gap = np.abs(aligned[5] - frames[0])[INSIDE].mean()
    assert gap < 0.7 * np.abs(frames[5] - frames[0])[INSIDE].mean()  # (relit, noisy frames)

    mean = ej.align_stack(frames, reference="mean", **STACK)
    assert mean.ok.all() and mean.settings["reference"] == "mean"
    error = np.linalg.norm(mean.field(5) - true[5], axis=-1)[INSIDE]
    assert np.sqrt(np.mean(error**2)) < 0.3


def test_cli_stack_freeform(tmp_path, capsys, stack):
    np.save(tmp_path / "in.npy", stack[0][:3])
    out = tmp_path / "out.tif"
    args = ["stack", str(tmp_path / "in.npy"), "--out", str(out), "--batch-size", "3"]
    assert cli.main([*args, "--freeform", "3x3", "--no-progress"]) == 0
    table = (tmp_path / "out.freeform.csv").read_text().splitlines()
    assert table[0].startswith("# ecc_jax.align_stack.freeform ") and len(table) == 2 + 3
    assert (tmp_path / "out.csv").read_text().splitlines()[1].startswith("frame,m00,")
    assert tifffile.imread(out).shape == (3, 96, 96)
    capsys.readouterr()
    assert cli.main([*args, "--freeform", "3by3"]) == 2
    assert "--freeform must look like 4x4" in capsys.readouterr().err
    assert cli.main([*args, "--freeform", "3x3", "--patches", "2x2"]) == 2
    assert cli.main([*args, "--freeform", "3x3", "--method", "ic"]) == 2
