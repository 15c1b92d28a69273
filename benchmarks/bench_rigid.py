"""Rigid stacks against jnormcorre: ``ej.align_stack`` (translation and Euclidean) beside
jnormcorre's rigid registration, frames per second and error, on jnormcorre's own
simulator stacks.

The stacks come from ``jnormcorre.simulation.SimData`` through ``benchmarks/peers.py`` in
the peers' venv (``--peers``): 100 frames of 128x128 (40 blobs) at shot noise 0.1 and 1.0,
and 60 frames of 256x256 (160 blobs) at 0.2; frame 0 is the reference. jnormcorre runs
``register_frames_to_template_rigid`` (upsampled DFT, factor 10, after compilation) in its
own process; ecc_jax runs ``ej.align_stack(frames, 0, motion=..., out=CSV)`` as users call
it: reading the chunks, tracking, the CSV written chunk by chunk, all timed. The two are
timed in turn, ``--repeats`` rounds, each round one jnormcorre process and two ecc_jax runs
per motion; medians. Both are timed alike, on warm calls: jnormcorre's process times
``peers.WARM_CALLS`` calls after its compiling one and reports their median (the first of
them alone varied 2-3x from process to process), and ecc_jax's run of a round is timed on a
call right after an untimed one: "s per stack" and the speed are those calls, medians over
the rounds. Beside them, "first call" is ecc_jax's untimed call of the round timed all the same:
the first after the peer's process has run (caches and thread pools cold), which a long
stack pays once, not per chunk.
Error: the largest of |dx|, |dy| against the simulator's shifts, median over frames 1..N-1,
of the warp's translation (its displacement at the frame's corner, pixel (0, 0)) and, beside
it, of its displacement at the frame's centre: the two differ only by a rotation's error
(Euclidean), which moves the corner 90 px from the centre of a 128x128 frame.

Run: ``python benchmarks/bench_rigid.py --peers ../peers/bin/python`` (``--repeats 3``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

import ecc_jax as ej

PEERS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "peers.py")
STACKS = (  # (name, shot noise, frames, side, blobs)
    ("128x128, noise 0.1", 0.1, 100, 128, 40),
    ("128x128, noise 1.0", 1.0, 100, 128, 40),
    ("256x256, noise 0.2", 0.2, 60, 256, 160),
)
MOTIONS = ("translation", "euclidean")


def peer(python: str, *args: str) -> None:
    subprocess.run([python, PEERS, *args], check=True, stdout=subprocess.DEVNULL)


def median_error(warps: np.ndarray, truth: np.ndarray, point) -> float:
    """The median over frames 1..N-1 (frame 0 is the reference) of max(|dx|, |dy|) (px)
    between where each warp (N, 3, 3) moves the (x, y) ``point`` and the true shift."""
    x = np.array([*point, 1.0])
    moved = warps[:, :2, :] @ x - x[:2]
    return float(np.median(np.abs(moved - truth).max(axis=1)[1:]))


def ecc_jax_run(frames: np.ndarray, motion: str, csv: str) -> tuple[np.ndarray, float]:
    """``align_stack`` as a user calls it, with its CSV: (warps (N, 3, 3), seconds)."""
    if os.path.exists(csv):
        os.remove(csv)  # else the run resumes from it
    start = time.perf_counter()
    res = ej.align_stack(frames, 0, motion=motion, out=csv, progress=False)
    seconds = time.perf_counter() - start
    return np.asarray(res.warps, np.float64), seconds


def stack_rows(python: str, stack: tuple, repeats: int, tmp: str) -> list[dict]:
    """One stack: jnormcorre and ecc_jax (each motion) timed in turn, ``repeats`` rounds;
    ecc_jax's first call of a round is timed apart (``first``)."""
    name, noise, n, side, blobs = stack
    path, report, csv = (os.path.join(tmp, f) for f in ("stack.npz", "peer.json", "out.csv"))
    sim = ["--shot-noise", str(noise), "--frames", str(n), "--size", str(side)]
    peer(python, "simulate", path, *sim, "--blobs", str(blobs))
    data = np.load(path)
    frames, truth = data["frames"], data["truth"]
    for motion in MOTIONS:
        ecc_jax_run(frames, motion, csv)  # compiles, untimed
    seconds = {s: [] for s in ("jnormcorre", *MOTIONS)}
    first = {motion: [] for motion in MOTIONS}
    warps = {}
    for _ in range(repeats):
        peer(python, "align", path, report, "--only", "jnormcorre")
        with open(report) as f:
            result = json.load(f)["jnormcorre"]
        warps["jnormcorre"] = np.tile(np.eye(3), (n, 1, 1))
        warps["jnormcorre"][:, :2, 2] = result["shifts"]
        seconds["jnormcorre"].append(result["seconds"])
        for motion in MOTIONS:
            first[motion].append(ecc_jax_run(frames, motion, csv)[1])
            warps[motion], s = ecc_jax_run(frames, motion, csv)
            seconds[motion].append(s)
    reference = statistics.median(seconds["jnormcorre"])
    rows = []
    centre = ((side - 1) / 2, (side - 1) / 2)
    for system, s in seconds.items():
        t = statistics.median(s)
        first_s = statistics.median(first[system]) if system in first else None
        rows.append(
            dict(
                stack=name,
                system="jnormcorre rigid" if system == "jnormcorre" else f"ecc_jax {system}",
                seconds=t,
                fps=n / t,
                speed=reference / t,
                first=first_s,
                first_speed=None if first_s is None else reference / first_s,
                error=median_error(warps[system], truth, (0, 0)),
                centre_error=median_error(warps[system], truth, centre),
            )
        )
    return rows


def first_call(row: dict) -> str:
    """The row's first-call cells (blank for jnormcorre, timed only after its compile)."""
    if row["first"] is None:
        return "| | |"
    return f"| {row['first']:.3f} | {row['first_speed']:.2f}x |"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--peers", required=True, help="the Python of the peers' venv")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    import jax

    print(
        f"# ecc_jax {ej.__version__}, jax {jax.__version__} ({jax.default_backend()}), "
        f"numpy {np.__version__}, Python {platform.python_version()}; median of "
        f"{args.repeats} interleaved rounds"
    )
    print(
        "| stack | system | s per stack | frames/s | speed vs jnormcorre | median error px "
        "| at the centre | first call s | first call vs jnormcorre |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for stack in STACKS:
            for r in stack_rows(args.peers, stack, args.repeats, tmp):
                print(
                    f"| {r['stack']} | {r['system']} | {r['seconds']:.3f} | {r['fps']:.0f} "
                    f"| {r['speed']:.2f}x | {r['error']:.4f} | {r['centre_error']:.4f} "
                    + first_call(r),
                    flush=True,
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
