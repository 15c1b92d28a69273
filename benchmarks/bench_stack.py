"""Frames per second on a long stack: ``ej.align_stack`` against a loop of ``cv2.findTransformECC``.

The stack is ``ecc_jax.synthetic.shaky_stack``: ``--frames`` frames of ``--size`` x ``--size`` cut
from ``skimage.data.camera()`` (512x512), frame i seen through a known Euclidean warp
(drift 0.02 px/frame in x, 0.01 in y, jitter sigma 1 px, rotation sigma 0.3 degrees; cubic
resampling), float32. Every frame is aligned to frame 0 with an affine warp, FA-ECC, no
prefilter (OpenCV ``gaussFiltSize=1``), in two settings:

* ``fixed``: exactly ``--iterations`` iterations (ecc_jax ``tol=0``; OpenCV criteria
  ``(COUNT | EPS, iterations, -1)``);
* ``rho stop``: stop when ``|delta rho| < 1e-6``, at most ``--iterations`` (ecc_jax
  ``tol=0, rho_tol=1e-6``; OpenCV ``(COUNT | EPS, iterations, 1e-6)``: the same rule).

ecc_jax runs ``align_stack(frames, 0, batch_size=--batch-size, track=True)`` on every JAX
device (``--host-devices N`` splits the CPU into N XLA devices, set before JAX starts): each
chunk's frames start from the last good warp of the chunk before. OpenCV is the loop a user
would write: each frame starts from its predecessor's warp. Both are timed end to end over the
whole stack (in memory), after an untimed warm-up (ecc_jax: one chunk, which compiles; OpenCV:
``--batch-size`` frames). Accuracy: the largest distance over the frame corners between the
returned warp and the true one, median and max over the frames.

Run: ``python benchmarks/bench_stack.py`` (1000 frames, 256x256); ``--frames 100`` for a quick
run; ``--host-devices 2`` to use both cores of a 2-core CPU as two devices; ``--video`` adds
the video path (decoding an mp4 of the stack, ``align_stack`` reading it, encoding the aligned
frames), each step timed on its own.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

RHO_TOL = 1e-6


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=1000, help="stack length (default 1000)")
    p.add_argument("--size", type=int, default=256, help="frame side, px (default 256)")
    p.add_argument("--iterations", type=int, default=30, help="iteration budget (default 30)")
    p.add_argument("--batch-size", type=int, default=64, help="align_stack chunk (default 64)")
    p.add_argument("--host-devices", type=int, help="split the CPU into N XLA devices")
    p.add_argument("--settings", nargs="+", default=["fixed", "rho stop"], metavar="S")
    p.add_argument(
        "--video",
        action="store_true",
        help="also time the video path: decoding an mp4 of the stack, align_stack reading "
        "it (rho stop), and encoding the aligned frames to mp4",
    )
    return p.parse_args(argv)


def corner_errors(warps: np.ndarray, truths: np.ndarray, side: int) -> np.ndarray:
    """Largest distance (px) over the four frame corners, per frame; inf for NaN warps."""
    import ecc_jax as ej

    errors = ej.corner_error(np.asarray(truths), np.asarray(warps), (side, side))  # float64
    return np.where(np.isfinite(errors), errors, np.inf)


def opencv_loop(frames: np.ndarray, iterations: int, eps: float):
    """findTransformECC of every frame to frame 0, each from its predecessor's warp:
    (warps (n, 3, 3), failures: the frames where OpenCV raised)."""
    import cv2

    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, iterations, eps)
    warps = np.tile(np.eye(3), (len(frames), 1, 1))
    W = np.eye(2, 3, dtype=np.float32)
    failures = 0
    for k, frame in enumerate(frames):
        try:
            _, W = cv2.findTransformECC(frames[0], frame, W, cv2.MOTION_AFFINE, criteria, None, 1)
        except cv2.error:
            failures += 1  # keep the last good warp, as align_stack(on_failure="last")
        warps[k, :2] = W
    return warps, failures


def run_setting(name: str, frames, truths, args) -> list[dict]:
    import ecc_jax as ej

    rho_tol, eps = (None, -1.0) if name == "fixed" else (RHO_TOL, RHO_TOL)
    options = dict(
        motion="affine",
        max_iters=args.iterations,
        tol=0.0,
        rho_tol=rho_tol,
        levels=1,
        blur_sigma=0.0,
    )
    options.update(batch_size=args.batch_size, progress=False)
    ej.align_stack(frames[: args.batch_size], 0, **options)  # compile (same chunk length)
    start = time.perf_counter()
    res = ej.align_stack(frames, 0, **options)
    ecc_jax_s = time.perf_counter() - start

    opencv_loop(frames[: args.batch_size], args.iterations, eps)  # warm-up
    start = time.perf_counter()
    cv_warps, cv_failures = opencv_loop(frames, args.iterations, eps)
    opencv_s = time.perf_counter() - start

    rows = []
    for library, seconds, warps, failed, iterations in (
        ("ej.align_stack", ecc_jax_s, res.warps, res.failed.size, res.iterations.mean()),
        ("cv2.findTransformECC loop", opencv_s, cv_warps, cv_failures, np.nan),
    ):
        errors = corner_errors(warps, truths, args.size)
        rows.append(
            dict(
                setting=name,
                library=library,
                fps=len(frames) / seconds,
                seconds=seconds,
                ratio=seconds / opencv_s,
                median=np.median(errors),
                max=errors.max(),
                failed=failed,
                iterations=iterations,
            )
        )
    return rows


def video_rows(frames, truths, args) -> list[dict]:
    """The video path, timed step by step on an mp4 of the stack (H.264, written untimed)."""
    import tempfile

    import ecc_jax as ej
    from ecc_jax import io

    options = dict(motion="affine", max_iters=args.iterations, tol=0.0, rho_tol=RHO_TOL)
    options.update(levels=1, blur_sigma=0.0, batch_size=args.batch_size, progress=False)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        clip, out = os.path.join(tmp, "clip.mp4"), os.path.join(tmp, "stabilised.mp4")
        io.write_stack(clip, [frames], frames.dtype, len(frames), fps=25)
        with io.open_stack(clip, grey=True) as video:
            start = time.perf_counter()
            for i in range(0, len(video), args.batch_size):
                video[i : i + args.batch_size]
            rows.append(dict(step="decode the mp4", seconds=time.perf_counter() - start))
            ej.align_stack(video[: args.batch_size], 0, **options)  # compile
            start = time.perf_counter()
            res = ej.align_stack(video, 0, **options)
            seconds = time.perf_counter() - start
            errors = corner_errors(res.warps, truths, args.size)
            rows.append(
                dict(
                    step="align_stack from the mp4, rho stop",
                    seconds=seconds,
                    median=np.median(errors),
                    max=errors.max(),
                )
            )
            start = time.perf_counter()
            io.write_stack(out, ej.warp_stack(video, res), video.dtype, len(video), fps=25)
            rows.append(
                dict(step="warp_stack + encode to mp4", seconds=time.perf_counter() - start)
            )
    for row in rows:
        row["fps"] = len(frames) / row["seconds"]
    return rows


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.host_devices:  # before JAX starts
        flag = f"--xla_force_host_platform_device_count={args.host_devices}"
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {flag}".strip()
    import cv2
    import jax

    import ecc_jax as ej
    from ecc_jax.synthetic import shaky_stack

    frames, truths = shaky_stack(
        args.frames, args.size, drift=(0.02, 0.01), jitter=1.0, rotation=0.3, seed=0
    )
    print(
        f"# {args.frames} frames {args.size}x{args.size}, affine, FA-ECC, float32, "
        f"{args.iterations} iterations at most, batch_size {args.batch_size}"
    )
    print(
        f"# ecc_jax {ej.__version__}, jax {jax.__version__} on {len(jax.devices())} "
        f"{jax.devices()[0].platform} device(s); OpenCV {cv2.__version__} "
        f"({cv2.getNumThreads()} threads); {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs"
    )
    print()
    print(
        "| setting | library | frames/s | s | time / OpenCV | median err px | max err px "
        "| failed | mean iterations |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for name in args.settings:
        for r in run_setting(name, frames, truths, args):
            print(
                f"| {r['setting']} | {r['library']} | {r['fps']:.1f} | {r['seconds']:.2f} | "
                f"{r['ratio']:.2f} | {r['median']:.2e} | {r['max']:.2e} | {r['failed']} | "
                f"{r['iterations']:.1f} |"
            )
    if args.video:
        print("\n| video step | frames/s | s | median err px | max err px |\n|---|---|---|---|---|")
        for r in video_rows(frames, truths, args):
            errors = f"{r['median']:.2e} | {r['max']:.2e}" if "median" in r else "| "
            print(f"| {r['step']} | {r['fps']:.1f} | {r['seconds']:.2f} | {errors} |")


if __name__ == "__main__":
    main()
