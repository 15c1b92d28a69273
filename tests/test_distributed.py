"""Stacks on several processes and under ``kill -9``: subprocess tests, each bounded in time.

``ecc-jax stack`` runs in worker processes (:data:`WORKER`): two under
``jax.distributed.initialize`` with a coordinator on 127.0.0.1 and one CPU device each, or one
alone with two CPU devices (``--xla_force_host_platform_device_count=2``). Each device then
aligns the same frames with the same compiled program, so the two runs give the same CSV byte
for byte and the same aligned TIFF (a run on one device differs by float32 rounding, about
2e-6 px: ``tests/test_stack.py``). Every run aligns the 24 uint8 frames of :func:`stack_file`.
"""

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import tifffile

from ecc_jax import cli
from ecc_jax.stack.distributed import EXIT_LOST
from ecc_jax.synthetic import shaky_stack

ROOT = Path(__file__).resolve().parents[1]  # the tree this file belongs to: its ecc_jax
N, BATCH = 24, 8
OPTIONS = ["--motion", "euclidean", "--batch-size", str(BATCH), "--max-iters", "30"]
TIMEOUT = 180  # s, for any one process
CACHE = None  # the compilation cache of the workers (a fixture sets it)
HEARTBEAT = 20  # s: heartbeat_timeout_seconds, the bound when JAX itself has to see a loss

# argv: process id, process count, coordinator port, the id of the process that stalls after
# its first chunk until it is killed (-1: none), then the arguments of ``ecc-jax stack``
WORKER = f"""
import functools, sys, time
import jax
pid, count, port, victim = map(int, sys.argv[1:5])
if count > 1:
    jax.distributed.initialize(
        f"127.0.0.1:{{port}}", num_processes=count, process_id=pid,
        heartbeat_timeout_seconds={HEARTBEAT},
    )
import ecc_jax as ej
from ecc_jax import cli

def recorded(done, total):
    print(f"recorded {{done}}", flush=True)
    if pid == victim:
        time.sleep(600)  # until the test kills this process

ej.align_stack = functools.partial(ej.align_stack, callback=recorded)
sys.exit(cli.main(["stack", *sys.argv[5:]]))
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module", autouse=True)
def compilation_cache(tmp_path_factory):
    """One compilation cache for the workers of this file: most of them compile one program."""
    global CACHE
    CACHE = tmp_path_factory.mktemp("compiled")


def start(cwd, *args, pid=0, count=1, port=0, victim=-1, devices=1) -> subprocess.Popen:
    """A worker process running ``ecc-jax stack ARGS`` in ``cwd``, its stdout and stderr to
    the files ``stdoutPID`` and ``stderrPID`` there (:func:`finish` closes them)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_", "ECC_"))}
    env.update(JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT), JAX_COMPILATION_CACHE_DIR=str(CACHE))
    if devices > 1:
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    cwd = Path(cwd)
    cwd.mkdir(exist_ok=True)
    logs = [open(cwd / f"{name}{pid}", "w") for name in ("stdout", "stderr")]  # noqa: SIM115
    argv = [sys.executable, "-c", WORKER, str(pid), str(count), str(port), str(victim)]
    process = subprocess.Popen(
        [*argv, *map(str, args), *OPTIONS, "--no-progress"],
        cwd=cwd,
        env=env,
        stdout=logs[0],
        stderr=logs[1],
    )
    process.logs = logs
    return process


def finish(process: subprocess.Popen, timeout=TIMEOUT) -> int:
    """The exit status of ``process`` (killed if it has not ended within ``timeout`` s)."""
    try:
        return process.wait(timeout)
    finally:
        process.kill()
        process.wait()
        for log in process.logs:
            log.close()


def wait_for(condition, process, timeout=TIMEOUT) -> None:
    end = time.monotonic() + timeout
    while not condition():
        assert process.poll() is None, f"the worker ended first (status {process.returncode})"
        assert time.monotonic() < end, "timed out"
        time.sleep(0.02)


def read(path) -> str:
    return Path(path).read_text()


@pytest.fixture(scope="module")
def stack_file(tmp_path_factory) -> Path:
    """24 uint8 frames of 64x64 (:func:`ecc_jax.synthetic.shaky_stack`) as a .npy file."""
    frames, _ = shaky_stack(N, 64, seed=1)
    path = tmp_path_factory.mktemp("input") / "frames.npy"
    np.save(path, np.clip(np.rint(frames), 0, 255).astype(np.uint8))
    return path


@pytest.fixture(scope="module")
def reference(stack_file, tmp_path_factory) -> Path:
    """The folder of an uninterrupted one-process run on two devices (aligned.tif/.csv)."""
    folder = tmp_path_factory.mktemp("reference")
    assert finish(start(folder, stack_file, "--out", "aligned.tif", devices=2)) in (0, 1)
    return folder


def assert_same_outputs(folder, reference) -> None:
    assert (folder / "aligned.csv").read_bytes() == (reference / "aligned.csv").read_bytes()
    np.testing.assert_array_equal(
        tifffile.imread(folder / "aligned.tif"), tifffile.imread(reference / "aligned.tif")
    )


# ----------------------------------------------------------------------------- processes
def test_two_processes_write_once_the_one_process_result(stack_file, reference, tmp_path):
    # each process in its own folder, the outputs given relative to it: what process 1
    # writes would land in its folder
    port, started = free_port(), time.monotonic()
    workers = [
        start(tmp_path / f"p{pid}", stack_file, "--out", "aligned.tif", pid=pid, count=2, port=port)
        for pid in (0, 1)
    ]
    codes = [finish(w) for w in workers]
    seconds = time.monotonic() - started
    assert codes[0] in (0, 1) and codes[1] == codes[0], read(tmp_path / "p0" / "stderr0")
    assert_same_outputs(tmp_path / "p0", reference)
    assert sorted(os.listdir(tmp_path / "p1")) == ["stderr1", "stdout1"]  # nothing written
    print(f"two processes: {seconds:.1f} s")


def kill_one_of_two(stack_file, tmp_path, victim: int):
    """Two processes; ``victim`` is killed after its first chunk. The survivor's exit code,
    its seconds from the kill to its exit, and its stderr."""
    survivor = 1 - victim
    port = free_port()
    args = (stack_file, "--out", "aligned.tif")
    workers = [start(tmp_path, *args, pid=pid, count=2, port=port, victim=victim) for pid in (0, 1)]
    wait_for(lambda: "recorded" in read(tmp_path / f"stdout{victim}"), workers[victim])
    workers[victim].send_signal(signal.SIGKILL)
    killed = time.monotonic()
    code = finish(workers[survivor], timeout=HEARTBEAT + 30)
    seconds = time.monotonic() - killed
    finish(workers[victim])
    return code, seconds, read(tmp_path / f"stderr{survivor}")


def test_a_dead_process_stops_the_other_with_a_message(stack_file, reference, tmp_path):
    code, seconds, err = kill_one_of_two(stack_file, tmp_path, victim=1)
    args = (stack_file, "--out", "aligned.tif")
    assert code == EXIT_LOST, err
    assert seconds < HEARTBEAT / 2, f"{seconds:.1f} s"  # at once, not at the heartbeat timeout
    assert "ProcessLostError: process 0 of 2" in err and "while aligning frames 8..15" in err
    assert "holds frames 0..7 (written by process 0)" in err and "resume" in err
    lines = read(tmp_path / "aligned.csv").splitlines(keepends=True)
    assert lines == read(reference / "aligned.csv").splitlines(keepends=True)[: 2 + BATCH]
    assert not (tmp_path / "aligned.tif").exists()
    print(f"the survivor stopped {seconds:.2f} s after the kill")

    # started again (here as one process on two devices), the run resumes from the CSV
    assert finish(start(tmp_path, *args, devices=2)) in (0, 1)
    out = read(tmp_path / "stdout0")
    assert "resuming from aligned.csv" in out
    assert "recorded 8\n" not in out and "recorded 16\n" in out
    assert_same_outputs(tmp_path, reference)


@pytest.mark.slow
def test_a_dead_coordinator_stops_the_others_at_once(stack_file, tmp_path):
    # process 0 runs the coordination service: JAX aborts the others (a C++ fatal error),
    # unless the failed gather is seen first
    code, seconds, err = kill_one_of_two(stack_file, tmp_path, victim=0)
    assert code in (-signal.SIGABRT, EXIT_LOST) and seconds < HEARTBEAT / 2, (code, seconds)
    assert "ProcessLostError" in err or "distributed service detected fatal errors" in err


# ----------------------------------------------------------------------------- kill -9
@pytest.mark.slow
def test_killed_twice_gives_the_uninterrupted_outputs(stack_file, reference, tmp_path, capsys):
    # one process on two devices, killed with SIGKILL after its first chunk, twice
    args = (stack_file, "--out", "aligned.tif")
    csv = tmp_path / "aligned.csv"
    for rows in (BATCH, 2 * BATCH):
        worker = start(tmp_path, *args, devices=2, victim=0)
        wait_for(lambda: f"recorded {rows}" in read(tmp_path / "stdout0"), worker)  # noqa: B023
        os.kill(worker.pid, signal.SIGKILL)
        assert finish(worker) == -signal.SIGKILL
        assert read(csv).count("\n") == 2 + rows and not (tmp_path / "aligned.tif").exists()

    # a CSV whose last row was cut by a kill and something written after it is refused
    broken = tmp_path / "broken.csv"
    broken.write_text(read(csv) + "16,1.0,0.0" + "garbage\n")
    argv = ["stack", stack_file, "--out", tmp_path / "b.tif", "--csv", broken, *OPTIONS]
    assert cli.main([*map(str, argv), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "broken.csv', row of frame 16: expected frame 16 with 10 fields" in err
    assert "Traceback" not in err

    assert finish(start(tmp_path, *args, devices=2)) in (0, 1)
    assert "resuming" in read(tmp_path / "stdout0")
    assert_same_outputs(tmp_path, reference)
