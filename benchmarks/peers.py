"""The microscopy peers, run in a venv of their own: jnormcorre's simulator and registration,
pystackreg and OpenCV's ``findTransformECC``, on translation stacks.

It imports no ecc_jax: ``bench_regimes.py`` runs it with the peers' Python (``--peers``) and
reads what it writes. Two commands:

* ``simulate OUT.npz --seed S --shot-noise A [--frames 100 --size 128 --blobs 40]``: a stack
  from ``jnormcorre.simulation.SimData`` (a static N(0, 1) pixel-scale background plus
  Gaussian blobs, each frame the base shifted by drift plus a jitter of up to 1 px with
  bilinear interpolation, plus per-frame shot noise), saved with its true shifts;
* ``base OUT.npy --seed S [--size 320 --blobs 40]``: SimData's base image alone (its
  static N(0, 1) background plus blobs), for stacks deformed elsewhere by known fields;
* ``pwrigid IN.npz OUT.json``: every frame registered to frame 0 by jnormcorre's
  piecewise-rigid path (``register_frames_to_template_pwrigid``: strides 48, overlaps 16,
  max shifts 6, max deviation 3, upsampling 10, jit + vmap), with the dense field it
  applies (its patch shifts resized by ``jax.image.resize``, cubic, as it does itself) in
  ecc_jax's convention, ``field[y, x] = (dx, dy)`` template -> frame, and its time for the
  whole stack after compilation;
* ``align IN.npz OUT.json [--only PEER ...]``: every frame registered to frame 0 by
  jnormcorre's rigid path (``register_frames_to_template_rigid``: upsampled DFT, factor
  10, jit + vmap), pystackreg (``StackReg.TRANSLATION``) and OpenCV (``findTransformECC``,
  its defaults: 50 iterations, ``|delta rho| < 0.001``, ``gaussFiltSize`` 5), each as
  ``(dx, dy)`` template -> image (ecc_jax's convention), with its time for the whole
  stack (jnormcorre's the median of ``WARM_CALLS`` calls after compilation).

Shims that jnormcorre 1.0.0 needs under current packages: ``jnp.fix`` (removed from JAX;
``jnp.trunc`` is the same) and ``tifffile.imsave`` (now ``imwrite``).

Setting up the peers' venv (beside the project's, never a dependency of it)::

    python3 -m venv ../peers
    ../peers/bin/pip install jnormcorre pystackreg opencv-python-headless
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import time
from importlib import metadata

import jax
import jax.numpy as jnp
import numpy as np
import tifffile

jnp.fix = jnp.trunc  # jnormcorre 1.0.0 calls jnp.fix, which JAX no longer has
tifffile.imsave = tifffile.imwrite  # and imports tifffile.imsave, now imwrite

import cv2  # noqa: E402
from jnormcorre import motion_correction  # noqa: E402
from jnormcorre.simulation import SimData  # noqa: E402
from pystackreg import StackReg  # noqa: E402

MAX_SHIFTS = (6, 6)  # jnormcorre's search window (px): jitter 1 px plus drift
CV_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 0.001)
# jnormcorre's timed calls after its compiling one: the first of them alone varied 0.067-0.2 s
# for the same 100 frames of 128x128 (a fresh process's caches and thread pool)
WARM_CALLS = 5


def simulate(out: str, seed: int, shot_noise: float, frames: int, size: int, blobs: int) -> None:
    """A SimData stack (the peer's own test settings: jitter 1 px, blob amplitude 5)."""
    np.random.seed(seed)  # noqa: NPY002 (SimData draws from numpy's global generator)
    sim = SimData(
        frames=frames,
        X=size,
        Y=size,
        n_blobs=blobs,
        noise_amplitude=0.2,
        blob_amplitude=5,
        max_drift=(0.0001, 0.01),
        max_jitter=1,
        background_noise=1,
        shot_noise=shot_noise,
    )
    with contextlib.redirect_stderr(io.StringIO()):  # its progress bar
        data, shifts = sim.simulate()
    # frame t (rows, cols) = base(r - sx_t, c - sy_t): template x (a column) -> image
    # x + sy_t - sy_0, template y -> y + sx_t - sx_0.
    shifts = np.asarray(shifts)
    truth = np.stack([shifts[:, 1] - shifts[0, 1], shifts[:, 0] - shifts[0, 0]], axis=1)
    np.savez(out, frames=data.astype(np.float32), truth=truth)


def base(out: str, seed: int, size: int, blobs: int) -> None:
    """SimData's base image (the peer's own test settings), saved as float32."""
    np.random.seed(seed)  # noqa: NPY002 (SimData draws from numpy's global generator)
    sim = SimData(frames=1, X=size, Y=size, n_blobs=blobs, noise_amplitude=0.2, blob_amplitude=5)
    np.save(out, sim.generate_base_image().astype(np.float32))


PWRIGID = dict(strides=48, overlaps=16, upsample=10, max_deviation=3)


def pwrigid(path: str, out: str) -> None:
    frames = np.load(path)["frames"]
    register = motion_correction.register_frames_to_template_pwrigid
    p = PWRIGID
    args = (p["strides"], p["strides"], p["overlaps"], p["overlaps"], MAX_SHIFTS, p["upsample"])
    stack, template = jnp.asarray(frames), jnp.asarray(frames[0])
    jax.block_until_ready(register(stack, template, *args, p["max_deviation"], 0.0))  # compile
    start = time.perf_counter()
    _, shifts = jax.block_until_ready(register(stack, template, *args, p["max_deviation"], 0.0))
    seconds = time.perf_counter() - start
    # Its patch grid, as it builds it (dim_grid in _register_to_template_pwrigid).
    spans = [n - p["strides"] - p["overlaps"] for n in frames.shape[1:]]
    grid = [s // p["strides"] + 1 + (s % p["strides"] > 0) for s in spans]
    fields = []
    for total in np.asarray(shifts):  # (tiles, 2): minus the (row, col) shift of each patch
        rows, cols = (-total[:, k].reshape(grid) for k in (0, 1))
        resize = [np.asarray(jax.image.resize(g, frames.shape[1:], "cubic")) for g in (cols, rows)]
        fields.append(np.stack(resize, axis=-1))  # frame(y + rows, x + cols) = template(y, x)
    np.savez(out, fields=np.asarray(fields, np.float32), seconds=seconds, grid=grid)


def _jnormcorre(frames: np.ndarray) -> tuple[np.ndarray, float]:
    """The shifts, and the median time of ``WARM_CALLS`` calls after the compiling one."""
    register = motion_correction.register_frames_to_template_rigid
    stack, template = jnp.asarray(frames), jnp.asarray(frames[0])
    jax.block_until_ready(register(stack, template, MAX_SHIFTS, 0.0))  # compile
    times = []
    for _ in range(WARM_CALLS):
        start = time.perf_counter()
        _, applied = jax.block_until_ready(register(stack, template, MAX_SHIFTS, 0.0))
        times.append(time.perf_counter() - start)
    applied = np.asarray(applied)  # the (row, col) shift that moves each frame onto frame 0
    return np.stack([-applied[:, 1], -applied[:, 0]], axis=1), float(np.median(times))


def _pystackreg(frames: np.ndarray) -> tuple[np.ndarray, float]:
    reg = StackReg(StackReg.TRANSLATION)
    start = time.perf_counter()
    matrices = np.array([reg.register(frames[0], frame) for frame in frames])
    return matrices[:, :2, 2], time.perf_counter() - start


def _opencv(frames: np.ndarray) -> tuple[np.ndarray, float]:
    shifts = []
    start = time.perf_counter()
    for frame in frames:
        warp = np.eye(2, 3, dtype=np.float32)
        try:
            _, warp = cv2.findTransformECC(
                frames[0], frame, warp, cv2.MOTION_TRANSLATION, CV_CRITERIA, None, 5
            )
            shifts.append(warp[:, 2])
        except cv2.error:
            shifts.append([np.nan, np.nan])
    return np.asarray(shifts, np.float64), time.perf_counter() - start


PEERS = ("jnormcorre", "pystackreg", "opencv")


def align(path: str, out: str, only=PEERS) -> None:
    frames = np.load(path)["frames"]
    peers = {"jnormcorre": _jnormcorre, "pystackreg": _pystackreg, "opencv": _opencv}
    peers = {name: run for name, run in peers.items() if name in only}
    report = {
        "versions": {
            name: metadata.version(package)
            for name, package in [
                ("jnormcorre", "jnormcorre"),
                ("pystackreg", "pystackreg"),
                ("opencv", "opencv-python-headless"),
                ("jax", "jax"),
            ]
        }
    }
    for name, run in peers.items():
        shifts, seconds = run(frames)
        report[name] = {"shifts": np.asarray(shifts).tolist(), "seconds": seconds}
    with open(out, "w") as f:
        json.dump(report, f)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    sim = commands.add_parser("simulate")
    sim.add_argument("out")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--shot-noise", type=float, default=0.1)
    sim.add_argument("--frames", type=int, default=100)
    sim.add_argument("--size", type=int, default=128)
    sim.add_argument("--blobs", type=int, default=40)
    b = commands.add_parser("base")
    b.add_argument("out")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--size", type=int, default=320)
    b.add_argument("--blobs", type=int, default=40)
    pw = commands.add_parser("pwrigid")
    pw.add_argument("stack")
    pw.add_argument("out")
    reg = commands.add_parser("align")
    reg.add_argument("stack")
    reg.add_argument("out")
    reg.add_argument("--only", nargs="+", default=list(PEERS), choices=PEERS)
    args = parser.parse_args(argv)
    if args.command == "simulate":
        simulate(args.out, args.seed, args.shot_noise, args.frames, args.size, args.blobs)
    elif args.command == "base":
        base(args.out, args.seed, args.size, args.blobs)
    elif args.command == "pwrigid":
        pwrigid(args.stack, args.out)
    else:
        align(args.stack, args.out, args.only)


if __name__ == "__main__":
    main()
