"""Video stacks: ``ej.open_stack`` on video files, ``ecc-jax stack`` with a video out.

The clips are made here with the library itself: the known shaky sequence of
``ecc_jax.synthetic.shaky_stack`` (64x64 crops of ``skimage.data.camera()``) encoded by
``ecc_jax.io.write_stack``, so nothing is downloaded. Encoding is lossy (H.264 or MPEG-4 at
about 1 grey level of mean error), so frames are compared with that tolerance.
"""

import os
import signal
import subprocess
import sys
import time

import av
import numpy as np
import pytest

import ecc_jax as ej
from ecc_jax import cli, io
from ecc_jax.synthetic import shaky_stack

SIZE = 64
N = 24
FPS = 12.5
OPTIONS = ["--motion", "euclidean", "--batch-size", "8", "--max-iters", "30", "--no-progress"]
CODEC_ERROR = 2.5  # grey levels, mean absolute, of an encoded and decoded frame
TOLERANCE = 0.25  # px at the frame corners, through the codec (0.13 measured)


@pytest.fixture(scope="module")
def shaky():
    """(frames (N, 64, 64) float32 grey levels 0..255, true warps (N, 3, 3))."""
    return shaky_stack(N, SIZE, seed=1)


@pytest.fixture(scope="module")
def clip(shaky, tmp_path_factory):
    """The shaky sequence as an mp4 file at FPS frames per second."""
    path = str(tmp_path_factory.mktemp("video") / "clip.mp4")
    io.write_stack(path, [shaky[0][:10], shaky[0][10:]], np.float32, N, fps=FPS)
    return path


def decoded(path, grey=True) -> np.ndarray:
    with io.open_stack(path, grey=grey) as video:
        return video[:]


@pytest.mark.parametrize("suffix", io.VIDEO_SUFFIXES)
def test_every_container_round_trips_frame_by_frame(shaky, tmp_path, suffix):
    path = str(tmp_path / f"clip{suffix}")
    io.write_stack(path, [shaky[0]], np.float32, N, fps=FPS)
    with io.open_stack(path) as video:
        assert isinstance(video, io.VideoStack)
        assert (video.shape, video.dtype, len(video), video.fps) == (
            (N, SIZE, SIZE, 3),
            np.uint8,
            N,
            FPS,
        )
        frames = video[:]
        # Random access decodes again from the start; consecutive slices continue.
        assert np.array_equal(video[5], frames[5])
        assert np.array_equal(video[2:4], frames[2:4])
        assert np.array_equal(video[4:N], frames[4:])
    assert np.array_equal(frames[..., 0], frames[..., 2])  # a grey scene stays grey
    luma = decoded(path)
    assert luma.shape == (N, SIZE, SIZE)
    assert np.abs(luma - shaky[0]).mean() < CODEC_ERROR


def test_a_grey_pixel_format_reads_grey_and_lossless_exactly(shaky, tmp_path):
    path = str(tmp_path / "grey.mkv")
    frames = np.clip(np.rint(shaky[0]), 0, 255).astype(np.uint8)
    with av.open(path, "w") as container:
        stream = container.add_stream("ffv1", rate=25)
        stream.width, stream.height, stream.pix_fmt = SIZE, SIZE, "gray"
        for frame in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="gray")))
        container.mux(stream.encode())
    with io.open_stack(path) as video:  # mkv gives no frame count: it is counted
        assert (video.shape, video.fps) == ((N, SIZE, SIZE), 25.0)
        assert np.array_equal(video[:], frames)


def test_bad_video_files_are_named(tmp_path):
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"garbage" * 50)
    with pytest.raises(ValueError, match="cannot read video .*broken.mp4"):
        io.open_stack(broken)
    with pytest.raises(ValueError, match="no such file"):
        io.open_stack(tmp_path / "missing.avi")
    with pytest.raises(ValueError, match="no frames to write"):
        io.write_video(str(tmp_path / "empty.mp4"), [], FPS)


def test_align_stack_reads_the_video_and_recovers_the_path(shaky, clip):
    res = ej.align_stack(clip, 0, motion="euclidean", batch_size=8, max_iters=30, progress=False)
    errors = np.asarray(ej.corner_error(shaky[1], res.warps, (SIZE, SIZE)))
    assert ej.Status.ok(res.status).all()
    assert errors.max() < TOLERANCE


def test_cli_writes_a_stabilised_video_at_the_same_fps(shaky, clip, tmp_path, capsys):
    out = str(tmp_path / "stabilised.mp4")
    assert cli.main(["stack", clip, "--out", out, *OPTIONS]) == 0
    assert "24 frames" in capsys.readouterr().out
    table = ej.StackAlignment.from_csv(str(tmp_path / "stabilised.csv"))
    with io.open_stack(out, grey=True) as video:
        assert (len(video), video.fps, video.shape[1:]) == (N, FPS, (SIZE, SIZE))
        aligned = video[:]
    # Each stabilised frame shows frame 0's scene where the warp kept it inside the frame.
    inside = np.asarray(ej.warp_image(np.ones((SIZE, SIZE)), table.warps[-1], (SIZE, SIZE))) == 1
    assert np.abs(aligned[-1].astype(float) - shaky[0][0])[inside].mean() < 2 * CODEC_ERROR

    sides = str(tmp_path / "sides.avi")
    options = [*OPTIONS, "--side-by-side", "--fps", "30", "--csv", str(tmp_path / "sides.csv")]
    assert cli.main(["stack", clip, "--out", sides, *options]) == 0
    with io.open_stack(sides, grey=True) as video:
        assert (video.shape, video.fps) == ((N, SIZE, 2 * SIZE), 30.0)
        both = video[:]
    assert np.abs(both[:, :, :SIZE].astype(float) - shaky[0]).mean() < 2 * CODEC_ERROR
    assert np.abs(both[:, :, SIZE:].astype(float) - aligned).mean() < 2 * CODEC_ERROR


@pytest.mark.slow
def test_a_killed_run_resumes_to_a_complete_video(tmp_path):
    """``kill -9`` mid-run, then the same command: the video is whole and equals an
    uninterrupted run's, and no partial file is left."""
    frames, _ = shaky_stack(160, SIZE, seed=2)
    clip = str(tmp_path / "long.mp4")
    io.write_stack(clip, [frames], np.float32, len(frames), fps=FPS)
    command = [sys.executable, "-m", "ecc_jax.cli", "stack", clip, *OPTIONS]
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {**os.environ, "PYTHONPATH": root, "ECC_JAX_NO_CACHE": "1"}

    killed = str(tmp_path / "killed.mp4")
    run = subprocess.Popen([*command, "--out", killed], env=env, stderr=subprocess.DEVNULL)
    csv = tmp_path / "killed.csv"
    deadline = time.monotonic() + 120
    while run.poll() is None and time.monotonic() < deadline:
        if csv.exists() and csv.read_text().count("\n") >= 2 + 16:  # settings, header, 2 chunks
            break
        time.sleep(0.05)
    run.send_signal(signal.SIGKILL)
    run.wait(timeout=30)
    rows = csv.read_text().count("\n") - 2
    assert 16 <= rows < len(frames), "the run was not killed mid-way"
    assert not os.path.exists(killed)

    resumed = subprocess.run([*command, "--out", killed], env=env, capture_output=True, timeout=180)
    assert resumed.returncode == 0, resumed.stderr.decode()[-2000:]
    assert "resuming" in resumed.stdout.decode()
    whole = str(tmp_path / "whole.mp4")
    assert subprocess.run([*command, "--out", whole], env=env, timeout=180).returncode == 0
    assert (tmp_path / "killed.csv").read_text() == (tmp_path / "whole.csv").read_text()
    assert np.array_equal(decoded(killed), decoded(whole))
    assert [name for name in os.listdir(tmp_path) if "partial" in name] == []
