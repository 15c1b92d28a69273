"""The defaults against OpenCV's defaults: accuracy on two protocols, and time per pair.

* OpenCV's own ECC accuracy tests (``tests/opencv_protocol.py``): cases passed (warp RMS
  <= 0.1 after 50 iterations from the identity) by ``cv2.findTransformECC`` with its
  defaults and by ``ej.align`` with each setting, and the cases OpenCV passes that a
  setting fails ("lost").
* The paper's protocol (Sec. IV; ``ej.experiments.make_pairs``: 100x100 target in
  ``camera``, sigma_i = 8, affine, start at the target's position): PoC (eq. 27 error <=
  1 px^2) per sigma_p, and the MSD (dB) over the pairs every setting converges.
  OpenCV runs with its defaults (50 iterations, stop at |delta rho| < 0.001, gaussFiltSize 5).
* Time per pair on the paper's pairs (all sigma_p together) and on OpenCV's test cases
  (affine): ``ej.align`` called pair by pair ("single"; compiled once, not timed) and
  ``ej.align_batch`` on all pairs ("batched"), against OpenCV's loop over the same float32
  pairs; medians of ``--repeats`` passes, and the ratio ecc_jax / OpenCV.

Settings: ecc_jax's defaults, and ``levels=1, blur_sigma=0`` (the paper's algorithm, the
defaults before issue 15). Run: ``python benchmarks/bench_defaults.py [--pairs 200]
[--cases 10] [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from functools import partial

import cv2
import jax
import jax.numpy as jnp
import numpy as np

# The protocols (and their helpers) are the tests' (tests/opencv_protocol.py): one definition.
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
import opencv_protocol as protocol  # noqa: E402

import ecc_jax as ej  # noqa: E402

IMAGES = ("camera", "astronaut", "coins", "moon", "coffee", "brick", "text")
SIGMAS_P = protocol.SIGMAS_P
SETTINGS = {"defaults": {}, "levels=1, blur_sigma=0": {"levels": 1, "blur_sigma": 0.0}}
T_MSD = protocol.T_MSD


# ----------------------------------------------------------------------------- accuracy
def opencv_test_counts(n: int) -> None:
    """Cases passed per variant by OpenCV's defaults and by each setting."""
    totals = {"OpenCV": 0, **dict.fromkeys(SETTINGS, 0)}
    lost = dict.fromkeys(SETTINGS, 0)
    print(f"OpenCV's ECC tests: {len(IMAGES)} images x {n} cases per variant")
    print(f"{'variant':24s} {'OpenCV':>7s} " + " ".join(f"{s:>24s}" for s in SETTINGS))
    for j, variant in enumerate(protocol.VARIANTS):
        cases = [
            c
            for i, name in enumerate(IMAGES)
            for c in protocol.cases(name, variant, n, 100 * i + j)
        ]
        cv_ok = np.array([protocol.opencv_rms(c, variant) for c in cases]) <= protocol.MAX_RMS
        row = [int(cv_ok.sum())]
        totals["OpenCV"] += row[0]
        for name, options in SETTINGS.items():
            ok = protocol.ecc_jax_rms(cases, variant, **options) <= protocol.MAX_RMS
            row.append(int(ok.sum()))
            totals[name] += row[-1]
            lost[name] += int((cv_ok & ~ok).sum())
        print(f"{variant:24s} {row[0]:7d} " + " ".join(f"{r:24d}" for r in row[1:]))
    print(f"{'total':24s} {totals['OpenCV']:7d} " + " ".join(f"{totals[s]:24d}" for s in SETTINGS))
    print(f"{'lost (OpenCV passes)':24s} {'':7s} " + " ".join(f"{lost[s]:24d}" for s in SETTINGS))


def paper_accuracy(n: int) -> None:
    print(
        f"\nThe paper's protocol: {n} pairs per sigma_p; PoC %, MSD dB over the pairs all converge"
    )
    for sigma_p in SIGMAS_P:
        pairs = protocol.paper_pairs(sigma_p, n)
        e = {"OpenCV": protocol.opencv_paper_errors(pairs)}
        for name, options in SETTINGS.items():
            e[name] = protocol.ecc_jax_paper_errors(pairs, **options)
        both = np.all([v <= T_MSD for v in e.values()], axis=0)
        cells = [
            f"{k}: PoC {100 * np.mean(v <= T_MSD):5.1f} MSD {10 * np.log10(v[both].mean()):6.2f}"
            for k, v in e.items()
        ]
        print(f"sigma_p {sigma_p:4.1f}  " + " | ".join(cells))


# ----------------------------------------------------------------------------- time
def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def time_workload(label: str, templates, images, inits, motion: str, cv_fn, repeats: int) -> None:
    """Single and batched time per pair of each setting against OpenCV's loop."""
    n = len(templates)
    t_dev, i_dev, w_dev = (jnp.asarray(x) for x in (templates, images, inits))
    cv = median_time(cv_fn, repeats) / n
    print(f"{label}: {n} pairs, OpenCV {1e3 * cv:.2f} ms per pair")
    for name, options in SETTINGS.items():

        def single(options=options):
            return [
                ej.align(t, i, init=w, motion=motion, **options).warp
                for t, i, w in zip(t_dev, i_dev, w_dev, strict=True)
            ]

        def batched(options=options):
            return ej.align_batch(t_dev, i_dev, init=w_dev, motion=motion, **options).warp

        single(), batched()  # compile
        s, b = median_time(single, repeats) / n, median_time(batched, repeats) / n
        print(
            f"  {name:24s} single {1e3 * s:6.2f} ms ({s / cv:4.2f}x)"
            f"  batched {1e3 * b:6.2f} ms ({b / cv:4.2f}x)"
        )


def speed(n: int, n_cases: int, repeats: int) -> None:
    print(f"\nTime per pair (median of {repeats}; ratio = ecc_jax / OpenCV)")
    parts = [protocol.paper_pairs(s, n // len(SIGMAS_P)) for s in SIGMAS_P]
    templates = np.concatenate([np.asarray(p.templates) for p in parts])
    images = np.concatenate([np.asarray(p.images) for p in parts])
    inits = np.broadcast_to(np.asarray(parts[0].init), (len(templates), 3, 3))
    paper_cv = partial(protocol.opencv_paper_warps, templates, images, inits[0, :2])
    label = "paper's pairs (sigma_p 2-14)"
    time_workload(label, templates, images, inits, "affine", paper_cv, repeats)
    cases = [
        c
        for i, name in enumerate(IMAGES)
        for c in protocol.cases(name, "affine", n_cases, 100 * i + 2)
    ]
    t = np.stack([c.template for c in cases])
    i = np.stack([c.image for c in cases])
    eye = np.broadcast_to(np.eye(3, dtype=np.float32), (len(cases), 3, 3))
    cases_cv = partial(protocol.opencv_paper_warps, t, i, eye[0, :2])
    time_workload("OpenCV's affine test cases", t, i, eye, "affine", cases_cv, repeats)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=200, help="paper pairs per sigma_p")
    parser.add_argument("--cases", type=int, default=10, help="OpenCV cases per variant and image")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    print(
        f"ecc_jax {ej.__version__} (kernel {ej.gram.kernel_available()}), jax {jax.__version__} "
        f"({jax.devices()[0].platform}), OpenCV {cv2.__version__}, "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores"
    )
    opencv_test_counts(args.cases)
    paper_accuracy(args.pairs)
    speed(args.pairs, args.cases, args.repeats)
    return 0


if __name__ == "__main__":
    sys.exit(main())
