"""Stacks: ``ej.align_stack``, ``ej.warp_stack``, the lazy readers and ``ecc-jax stack``.

Every case aligns 64x64 float32 frames (integer frames are aligned in float32 too) with the
same options (``OPTIONS``), so one compiled program serves the whole file; the memory case
uses 32x32 frames and the device case runs in a subprocess.
"""

import json
import os
import subprocess
import sys
import textwrap
import tracemalloc

import numpy as np
import pytest
import tifffile
from skimage import io

import ecc_jax as ej
from ecc_jax import cli
from ecc_jax.io import TiffStack
from ecc_jax.stack.frames import Frames
from ecc_jax.synthetic import shaky_stack

SIZE = 64
N = 24
BATCH = 8
OPTIONS = dict(motion="euclidean", batch_size=BATCH, max_iters=30, progress=False)
TOLERANCE = 0.1  # px at the frame corners (cubic-resampled frames, bilinear alignment)


@pytest.fixture(scope="module")
def shaky():
    """(frames (N, 64, 64) float32, true warps (N, 3, 3) frame 0 -> frame i)."""
    return shaky_stack(N, SIZE, seed=1)


def corner_errors(warps, truths, side=SIZE) -> np.ndarray:
    return np.asarray(ej.corner_error(truths, warps, (side, side)))


def as_uint8(frames) -> np.ndarray:
    return np.clip(np.rint(frames), 0, 255).astype(np.uint8)


def write_folder(folder, frames) -> None:
    folder.mkdir()
    for k, frame in enumerate(frames):
        io.imsave(folder / f"f{k:03d}.png", frame, check_contrast=False)


# ----------------------------------------------------------------------------- accuracy
def test_drifting_stack_recovered(shaky):
    frames, truths = shaky
    res = ej.align_stack(frames, 0, **OPTIONS)
    assert isinstance(res, ej.StackAlignment) and len(res) == N
    assert res.warps.shape == (N, 3, 3) and res.rho.shape == res.status.shape == (N,)
    assert np.all(res.status == ej.Status.CONVERGED) and res.failed.size == 0
    assert corner_errors(res.warps, truths).max() < TOLERANCE
    assert res.settings["motion"] == "euclidean" and res.settings["frames"] == N

    # warp_stack brings every frame onto frame 0 (inside the margin the drift uncovers)
    chunks = list(ej.warp_stack(frames, res, batch_size=BATCH))
    assert [len(c) for c in chunks] == [BATCH] * (N // BATCH)
    aligned = np.concatenate(chunks)
    inner = np.s_[:, 8:-8, 8:-8]
    before = np.abs(frames - frames[0])[inner].mean()
    after = np.abs(aligned - frames[0])[inner].mean()
    assert after < 0.5 * before  # what is left is resampling (cubic, then bilinear)


def test_references(shaky):
    frames, truths = shaky
    by_index = ej.align_stack(frames, 5, **OPTIONS)
    relative = truths @ np.linalg.inv(truths[5])  # frame 5 -> frame i
    assert corner_errors(by_index.warps, relative).max() < TOLERANCE
    by_image = ej.align_stack(frames, frames[5], **OPTIONS)
    np.testing.assert_array_equal(by_image.warps, by_index.warps)
    last = ej.align_stack(frames, -1, **OPTIONS)
    assert corner_errors(last.warps, truths @ np.linalg.inv(truths[-1])).max() < TOLERANCE

    # the running mean lives on frame 0's grid
    mean = ej.align_stack(frames, "mean", **OPTIONS)
    assert np.all(mean.ok) and corner_errors(mean.warps, truths).max() < TOLERANCE
    assert mean.settings["reference"] == "mean"


def test_tracking_follows_a_drift():
    frames, truths = shaky_stack(N, SIZE, seed=2, drift=(1.0, 0.6))  # 27 px by the end
    tracked = ej.align_stack(frames, 0, **OPTIONS)
    assert np.all(tracked.ok) and corner_errors(tracked.warps, truths).max() < TOLERANCE
    untracked = ej.align_stack(frames, 0, **{**OPTIONS, "track": False})
    assert corner_errors(untracked.warps, truths)[-8:].min() > 1.0  # lost from the identity


def test_failed_frame_is_kept(shaky, tmp_path):
    frames, truths = shaky
    frames = frames.copy()
    frames[10] = 100.0  # flat: no alignment possible
    last = ej.align_stack(frames, 0, out=tmp_path / "last.csv", **OPTIONS)
    assert last.status[10] == ej.Status.DEGENERATE and list(last.failed) == [10]
    np.testing.assert_array_equal(last.warps[10], last.warps[9])
    good = np.arange(N) != 10
    assert corner_errors(last.warps[good], truths[good]).max() < TOLERANCE
    rows = (tmp_path / "last.csv").read_text().splitlines()
    assert rows[2 + 10].startswith("10,") and ",DEGENERATE," in rows[2 + 10]
    assert ej.StackAlignment.from_csv(tmp_path / "last.csv").status[10] == ej.Status.DEGENERATE

    identity = ej.align_stack(frames, 0, on_failure="identity", **OPTIONS)
    np.testing.assert_array_equal(identity.warps[10], np.eye(3))
    np.testing.assert_array_equal(identity.warps[good], last.warps[good])


# ----------------------------------------------------------------------------- resuming
class InterruptedRunError(Exception):
    pass


def stop_after(frames_done: int):
    def callback(done, total):
        if done >= frames_done:
            raise InterruptedRunError

    return callback


def test_resume_gives_the_same_csv(shaky, tmp_path):
    frames, _ = shaky
    options = {**OPTIONS, "reference": "mean"}  # the running mean must be restored too
    full = tmp_path / "full.csv"
    expected = ej.align_stack(frames, out=full, **options)
    assert len(full.read_text().splitlines()) == 2 + N

    part = tmp_path / "part.csv"
    with pytest.raises(InterruptedRunError):
        ej.align_stack(frames, out=part, callback=stop_after(2 * BATCH), **options)
    assert len(part.read_text().splitlines()) == 2 + 2 * BATCH
    with open(part, "a") as f:
        f.write("16,1.0,0.0")  # a row cut short by a kill
    resumed = ej.align_stack(frames, out=part, **options)
    assert part.read_bytes() == full.read_bytes()
    np.testing.assert_array_equal(resumed.warps, expected.warps)

    # rows past the last whole chunk are aligned again, with the chunks of the full run
    lines = full.read_text().splitlines(keepends=True)
    part.write_text("".join(lines[: 2 + BATCH + 3]))
    ej.align_stack(frames, out=part, **options)
    assert part.read_bytes() == full.read_bytes()

    # a finished table is read back, nothing is aligned again
    def never(done, total):
        raise AssertionError("nothing is left to align")

    again = ej.align_stack(frames, out=full, callback=never, **options)
    np.testing.assert_array_equal(again.warps, expected.warps)

    # a CSV written before an align option existed resumes: the option ran at its default
    head, rest = full.read_text().split("\n", 1)
    settings = json.loads(head.split(" ", 2)[2])
    del settings["options"]["uncertainty"]
    older = tmp_path / "older.csv"
    older.write_text(f"# ecc_jax.align_stack {json.dumps(settings)}\n{rest}")
    ej.align_stack(frames, out=older, callback=never, **options)

    with pytest.raises(ValueError, match="other settings.*motion: 'euclidean' there, 'affine'"):
        ej.align_stack(frames, out=full, **{**options, "motion": "affine"})
    with pytest.raises(ValueError, match="other settings.*max_iters"):
        ej.align_stack(frames, out=full, **{**options, "max_iters": 5})


# ----------------------------------------------------------------------------- streaming
class Recorder:
    """An array-like over a memmap that records the largest slice read."""

    def __init__(self, array):
        self.array, self.largest = array, 0
        self.shape, self.dtype = array.shape, array.dtype

    def __getitem__(self, key):
        rows = self.array[key]
        self.largest = max(self.largest, len(rows))
        return rows


def test_memmap_of_2000_frames_streams_with_bounded_memory(tmp_path):
    frames, _ = shaky_stack(N, 32, seed=3)
    path = tmp_path / "stack.npy"
    stack = np.lib.format.open_memmap(path, mode="w+", dtype=np.float32, shape=(2000, 32, 32))
    for start in range(0, 2000, N):
        stack[start : start + N] = frames[: 2000 - start]
    stack.flush()
    del stack
    options = dict(motion="translation", batch_size=100, max_iters=5, progress=False)
    mapped = ej.open_stack(path)
    assert isinstance(mapped, np.memmap) and mapped.shape == (2000, 32, 32)
    ej.align_stack(mapped[:100], **options)  # compile outside the measurement

    recorder = Recorder(mapped)
    tracemalloc.start()
    res = ej.align_stack(recorder, out=tmp_path / "warps.csv", **options)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert len(res) == 2000 and np.all(res.ok)
    assert recorder.largest == 100  # one chunk at a time
    assert peak < mapped.nbytes / 4  # 8 MB of frames; a chunk is 0.4 MB


def test_chunks_are_equal_and_resume_where_they_were_cut(shaky, tmp_path):
    frames, truths = shaky  # 24 frames at batch_size=10: three chunks of 8, none padded
    sizes = [Frames(np.zeros((n, 2, 2))).chunk_size(64) for n in (1, 64, 65, 100, 129)]
    assert sizes == [1, 64, 33, 50, 43]
    recorder = Recorder(frames)
    options = {**OPTIONS, "batch_size": 10}
    full = tmp_path / "full.csv"
    res = ej.align_stack(recorder, 0, out=full, **options)
    assert recorder.largest == 8 and np.all(res.ok)
    assert corner_errors(res.warps, truths).max() < TOLERANCE
    lines = full.read_text().splitlines(keepends=True)
    part = tmp_path / "part.csv"
    part.write_text("".join(lines[: 2 + 8 + 5]))  # a run killed in its second chunk
    ej.align_stack(frames, 0, out=part, **options)
    assert part.read_bytes() == full.read_bytes()


def test_tiff_and_folder_stacks(shaky, tmp_path):
    frames, truths = shaky
    frames16 = np.rint(frames * 257).astype(np.uint16)
    tifffile.imwrite(tmp_path / "stack.tif", frames16)
    with TiffStack(tmp_path / "stack.tif") as tiff:
        assert len(tiff) == N and tiff.shape == (N, SIZE, SIZE) and tiff.dtype == np.uint16
        np.testing.assert_array_equal(tiff[3:5], frames16[3:5])
        np.testing.assert_array_equal(tiff[-1], frames16[-1])
        from_tiff = ej.align_stack(tiff, 0, **OPTIONS)
    in_memory = ej.align_stack(frames16, 0, **OPTIONS)
    np.testing.assert_array_equal(from_tiff.warps, in_memory.warps)
    assert corner_errors(from_tiff.warps, truths).max() < TOLERANCE

    write_folder(tmp_path / "frames", as_uint8(frames))
    from_folder = ej.align_stack(str(tmp_path / "frames"), 0, **OPTIONS)
    assert corner_errors(from_folder.warps, truths).max() < TOLERANCE


# ----------------------------------------------------------------------------- bad input
def test_bad_folders_and_files(tmp_path):
    frame = np.zeros((SIZE, SIZE), np.uint8)
    mixed = tmp_path / "mixed"
    write_folder(mixed, [frame, frame])
    io.imsave(mixed / "f002.png", np.zeros((32, 32), np.uint8), check_contrast=False)
    with pytest.raises(ValueError, match=r"f002\.png' has shape \(32, 32\).*same shape"):
        ej.align_stack(str(mixed), **OPTIONS)

    garbage = tmp_path / "garbage"
    write_folder(garbage, [frame])
    (garbage / "f001.png").write_bytes(b"not a PNG")
    with pytest.raises(ValueError, match=r"cannot read image .*f001\.png"):
        ej.align_stack(garbage, **OPTIONS)

    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("no images here")
    with pytest.raises(ValueError, match="holds no images"):
        ej.open_stack(tmp_path / "empty")
    with pytest.raises(ValueError, match="no such file or folder"):
        ej.open_stack(tmp_path / "missing.tif")
    with pytest.raises(ValueError, match="is not a stack"):
        ej.open_stack(tmp_path / "empty" / "notes.txt")

    with tifffile.TiffWriter(tmp_path / "mixed.tif") as tif:
        tif.write(frame)
        tif.write(np.zeros((32, 32), np.uint8))
    with pytest.raises(ValueError, match=r"page 1 of .*mixed\.tif' has shape \(32, 32\)"):
        TiffStack(tmp_path / "mixed.tif")[0:2]


def test_bad_arguments(shaky):
    frames, _ = shaky
    cases = [
        (dict(frames=np.zeros((5, 5))), ValueError, r"stack \(N, H, W\)"),
        (dict(frames=np.zeros((0, 8, 8))), ValueError, "empty"),
        (dict(frames=[frames[0], frames[0, :32]]), ValueError, r"frames\[1\] has shape"),
        (dict(frames=42), TypeError, "frames must be"),
        (dict(reference=N), ValueError, "reference index 24 is out of range"),
        (dict(reference="median"), ValueError, "reference must be"),
        (dict(reference=np.zeros((8, 8, 3))), ValueError, r"reference image must have shape"),
        (dict(on_failure="drop"), ValueError, "on_failure must be one of"),
        (dict(batch_size=0), ValueError, "batch_size must be an integer >= 1"),
        (dict(init="search"), ValueError, "needs track=False"),
        (dict(init=np.eye(2)), ValueError, "init must be"),
        (dict(history=True), TypeError, "unexpected keyword arguments \\['history'\\]"),
        (dict(image_mask=np.ones((2, SIZE, SIZE))), ValueError, "image_mask must be one 2-D"),
        (dict(motion="shear"), ValueError, "motion"),
    ]
    for change, error, message in cases:
        kwargs = {"frames": frames, **OPTIONS, **change}
        with pytest.raises(error, match=message):
            ej.align_stack(**kwargs)


# ----------------------------------------------------------------------------- devices
SHARDED = """
import json, os
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
import jax, numpy as np
import ecc_jax as ej
from ecc_jax.synthetic import shaky_stack

frames, truths = shaky_stack(13, 48, seed=4)
options = dict(reference="mean", motion="euclidean", batch_size=5, max_iters=30, progress=False)
two = ej.align_stack(frames, devices=jax.devices(), **options)
one = ej.align_stack(frames, devices=jax.devices()[:1], **options)
print(json.dumps({
    "devices": len(jax.devices()),
    "warps": float(np.abs(two.warps - one.warps).max()),
    "rho": float(np.abs(two.rho - one.rho).max()),
    "status": bool(np.array_equal(two.status, one.status)),
    "ok": bool(two.ok.all()),
}))
"""


def test_two_devices_give_the_single_device_result():
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    done = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(SHARDED)],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["devices"] == 2 and result["ok"] and result["status"]
    assert result["warps"] < 1e-5 and result["rho"] < 1e-5  # float32 rounding (2e-6 seen)


# ----------------------------------------------------------------------------- CLI
def run_stack_cli(*args):
    common = ["--motion", "euclidean", "--batch-size", str(BATCH), "--max-iters", "30"]
    return cli.main(["stack", *map(str, args), *common, "--no-progress"])


def test_cli_stack(shaky, tmp_path, capsys):
    frames, truths = shaky
    frames = as_uint8(frames)
    frames[7] = 50  # a flat frame: reported, kept with the last good warp
    write_folder(tmp_path / "in", frames)
    out = tmp_path / "aligned.tif"
    assert run_stack_cli(tmp_path / "in", "--out", out) == 1
    captured = capsys.readouterr()
    assert "23 CONVERGED, 1 DEGENERATE" in captured.out and "failed frames" in captured.out
    assert "1 of 24 frames failed" in captured.err
    aligned = tifffile.imread(out)
    assert aligned.shape == (N, SIZE, SIZE) and aligned.dtype == np.uint8
    table = ej.StackAlignment.from_csv(tmp_path / "aligned.csv")
    assert list(table.failed) == [7]
    good = np.arange(N) != 7
    assert corner_errors(table.warps[good], truths[good]).max() < TOLERANCE

    # a second run resumes from the CSV: nothing to align, the same table
    csv_before = (tmp_path / "aligned.csv").read_bytes()
    assert run_stack_cli(tmp_path / "in", "--out", out) == 1
    assert "resuming" in capsys.readouterr().out
    assert (tmp_path / "aligned.csv").read_bytes() == csv_before

    # a multi-page TIFF in, a folder of frames out (its CSV inside), an image as reference,
    # the other fallback
    tifffile.imwrite(tmp_path / "in.tif", frames)
    io.imsave(tmp_path / "reference.png", frames[0], check_contrast=False)
    folder = tmp_path / "aligned"
    extra = ["--reference", tmp_path / "reference.png", "--on-failure", "identity"]
    assert run_stack_cli(tmp_path / "in.tif", "--out", folder, *extra) == 1
    assert sorted(os.listdir(folder))[:2] == ["frame_000000.png", "frame_000001.png"]
    assert len(os.listdir(folder)) == N + 1  # and warps.csv
    again = ej.StackAlignment.from_csv(folder / "warps.csv")
    np.testing.assert_array_equal(again.warps[good], table.warps[good])
    np.testing.assert_array_equal(again.warps[7], np.eye(3))


def test_cli_stack_errors(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert run_stack_cli(tmp_path / "empty", "--out", tmp_path / "out.tif") == 2
    err = capsys.readouterr().err
    assert "holds no images" in err and "Traceback" not in err
    assert run_stack_cli(tmp_path / "missing", "--out", tmp_path / "out.tif") == 2
    assert "no such file or folder" in capsys.readouterr().err
    assert cli.main(["stack", str(tmp_path), "--out", str(tmp_path)]) == 2
    assert "is INPUT" in capsys.readouterr().err


def test_uncertainty_adds_corner_std_columns(shaky, tmp_path):
    frames, _ = shaky
    out = tmp_path / "std.csv"
    res = ej.align_stack(frames[:8], out=out, uncertainty=True, **OPTIONS)
    assert res.corner_std.shape == (8, 4)
    assert np.all(np.isfinite(res.corner_std[res.ok]))
    assert np.all(res.corner_std[1:][res.ok[1:]] > 0)
    # frame 0 is the reference, aligned to itself: its residual shows no noise at all
    np.testing.assert_allclose(res.corner_std[0], 0, atol=1e-6)
    header = out.read_text().splitlines()[1].split(",")
    assert header[-4:] == [f"corner_std{k}" for k in range(4)]
    back = ej.StackAlignment.from_csv(out)
    np.testing.assert_array_equal(back.corner_std, res.corner_std)
    without = ej.align_stack(frames[:8], **OPTIONS)
    assert np.all(np.isnan(without.corner_std))
