"""Per-iteration cost of each method against template size K and parameter count N.

Evangelidis & Psarakis (2008) state an iteration's cost as O(K N^2) for FA-ECC (the
Hessian of the K x N Jacobian, rebuilt every iteration), O(K N) for IC-ECC (Jacobian and
Hessian of the template, computed once) and O(K (N + 2)^2) for SIC (the Hessian of the
warp-and-appearance steepest-descent images, rebuilt every iteration). This script
measures the time of one iteration of each of ``ej.align``'s methods, ``fa-ecc``,
``ic-ecc``, ``fa-lk``, ``sic`` and ``optimistix`` (default solver, Levenberg-Marquardt):

* against K: square templates of side 32, 64, 128 and 256 (K = 1024 ... 65536), affine
  motion (N = 6);
* against N: ``translation`` (2), ``euclidean`` (3), ``similarity`` (4), ``affine`` (6) and
  ``homography`` (8), at one K (128x128 by default).

Data: the template is the centred s x s crop of ``skimage.data.camera()`` (512x512,
float32); the image is the camera image warped (bilinearly) by a fixed small homography
about the template's centre (corners of a 256x256 template move by about 1 px), on the
(s + 32) x (s + 32) window around the template, so the image grows with K (as does the
fixed cost of its gradients) and the template stays inside it: every sample is valid
(IC-ECC's lost-pixel correction is skipped, its O(K N) regime). Every method starts from
the template's position in the window (a pure translation); one pair, single scale, no
blur, bilinear sampling.

Method: each configuration (K, motion, method) is compiled twice, as
``jax.jit(functools.partial(ej.align, motion=..., method=..., tol=0.0, max_iters=j))``
with ``j = j1`` and ``j = j2`` (default 5 and 25; ``tol=0`` runs exactly ``max_iters``
iterations; every call is checked to end with status MAX_ITERS after ``j`` iterations).
All configurations are compiled ahead (``lower().compile()``, not timed) and warmed up.
The timed samples are then taken round-robin over all configurations, the ``j1`` and ``j2``
calls of a configuration next to each other, so that the slow drift of a shared machine
hits every method alike; a sample loops short calls to last at least ``--min-seconds``.
With ``T(j)`` the median over ``--repeats`` samples of one call's time,

    per-iteration time = (T(j2) - T(j1)) / (j2 - j1),
    fixed cost         = T(j1) - j1 * per-iteration time,

so the per-call work (argument checks, building the problem: image gradients, packing the
sampled channels; IC-ECC's and SIC's template Jacobian; the final rho) drops out of the
first and is the second. The spread column of the raw table is half the interquartile
range of the per-round paired differences ``(t(j2) - t(j1)) / (j2 - j1)``. The log-log slope
is the least-squares slope of log(per-iteration time) against log K (or log N): 1 means
linear in K; against N, 2 would be a cost dominated by an O(N^2) term and 0 one that does
not depend on N (sampling the image, O(K)).

On the CPU, JAX's QR (the default linear solver of optimistix's Levenberg-Marquardt is
``lineax.QR``) calls the LAPACK of scipy's OpenBLAS, whose own threads compete with XLA's
and with other processes: on a loaded 2-core machine a K x 6 QR then takes 10-20 ms
instead of 0.1-1.5 ms. ``OPENBLAS_NUM_THREADS=1 python benchmarks/bench_methods.py``
removes that; the header prints the setting.

Run: ``python benchmarks/bench_methods.py`` (5-10 minutes on a 2-core CPU, half of it
compiling 80 functions; ``--repeats R`` samples per timing, default 15). ``--quick`` is a
smoke run: sides 32 and 64, affine only, j = 2 and 12, 5 repeats (about a minute, mostly
compiling 20 functions).
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import partial

import numpy as np
from bench_opencv import grey, near_identity_affine, translation

METHODS = ("fa-ecc", "ic-ecc", "fa-lk", "sic", "optimistix")
MOTIONS = ("translation", "euclidean", "similarity", "affine", "homography")
SIDES = (32, 64, 128, 256)
SOURCE = "camera"  # skimage.data image, 512x512
MARGIN = 16  # px of image around the template on each side


@dataclass
class Config:
    side: int
    motion: str
    method: str
    n_params: int
    compiled: dict = field(default_factory=dict)  # j -> compiled function
    number: dict = field(default_factory=dict)  # j -> calls per timed sample
    samples: dict = field(default_factory=dict)  # j -> [seconds per call]
    ok: bool = True  # every checked call ended MAX_ITERS after j iterations

    @property
    def pixels(self) -> int:
        """K, the template's pixel count."""
        return self.side * self.side

    def median(self, j: int) -> float:
        return statistics.median(self.samples[j])

    def per_iteration(self, j1: int, j2: int) -> float:
        return (self.median(j2) - self.median(j1)) / (j2 - j1)

    def fixed(self, j1: int, j2: int) -> float:
        return self.median(j1) - j1 * self.per_iteration(j1, j2)

    def spread(self, j1: int, j2: int) -> float:
        d = [(b - a) / (j2 - j1) for a, b in zip(self.samples[j1], self.samples[j2], strict=True)]
        if len(d) < 4:
            return float("nan")
        q = statistics.quantiles(d, n=4)
        return (q[2] - q[0]) / 2


def true_homography(seed: int = 0) -> np.ndarray:
    """A fixed near-identity homography about the camera image's centre (255.5, 255.5)."""
    rng = np.random.default_rng(seed)
    A = near_identity_affine(rng, 0.0, 0.005, 1.0)
    A[2, :2] = rng.uniform(-5e-6, 5e-6, 2)  # perspective: ~0.1 px at 128 px from the centre
    C = translation(255.5, 255.5)
    return C @ A @ np.linalg.inv(C)


def make_pair(side: int, A: np.ndarray, margin: int = MARGIN):
    """Template (the centred ``side`` x ``side`` crop of the camera image), image (the camera
    image warped by ``A``, on the window ``margin`` px wider on each side) and init (the
    template's position in the window), float32 numpy arrays.

    With ``T`` the crop's and ``S`` the window's offset, template(x) = camera(T x) =
    image(S^-1 A^-1 T x): the true warp is ``S^-1 A^-1 T``, the init ``S^-1 T``.
    """
    import ecc_jax as ej

    src = grey(SOURCE)
    x0 = (src.shape[0] - side) // 2
    T, S = translation(x0, x0), translation(x0 - margin, x0 - margin)
    template = src[x0 : x0 + side, x0 : x0 + side]
    window = side + 2 * margin
    image = np.asarray(ej.warp_image(src, A @ S, (window, window)))
    init = np.linalg.inv(S) @ T
    return template.astype(np.float32), image.astype(np.float32), init.astype(np.float32)


def compile_config(cfg: Config, j: int, args):
    import jax

    import ecc_jax as ej

    fn = partial(
        ej.align,
        motion=cfg.motion,
        method=cfg.method,
        tol=0.0,
        max_iters=j,
        levels=1,
        blur_sigma=0.0,
    )
    t, i, w0 = args
    return jax.jit(fn).lower(t, i, init=w0).compile()


def check_and_calibrate(cfg: Config, j: int, args, min_seconds: float) -> None:
    """Warm up, check the status and iteration count, choose the calls per sample."""
    import jax

    import ecc_jax as ej

    t, i, w0 = args
    f = cfg.compiled[j]
    res = jax.block_until_ready(f(t, i, init=w0))
    cfg.ok &= int(res.status) == ej.Status.MAX_ITERS and int(res.iterations) == j
    cfg.ok &= bool(np.isfinite(float(res.rho)))
    start = time.perf_counter()
    jax.block_until_ready(f(t, i, init=w0))
    once = time.perf_counter() - start
    cfg.number[j] = max(1, math.ceil(min_seconds / max(once, 1e-9)))
    cfg.samples[j] = []


def sample(cfg: Config, j: int, args) -> None:
    """One timed sample: ``number`` back-to-back calls, seconds per call."""
    import jax

    t, i, w0 = args
    f, number = cfg.compiled[j], cfg.number[j]
    start = time.perf_counter()
    for _ in range(number):
        jax.block_until_ready(f(t, i, init=w0))
    cfg.samples[j].append((time.perf_counter() - start) / number)


def loglog_slope(x, y) -> float:
    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(x) < 2 or not np.all(y > 0):
        return float("nan")
    return float(np.polyfit(np.log(x), np.log(y), 1)[0])


def us(seconds: float) -> str:
    return f"{1e6 * seconds:.0f}" if abs(1e6 * seconds) >= 10 else f"{1e6 * seconds:.1f}"


def pivot(title: str, label: str, rows, methods, cell, extra=()) -> str:
    """A Markdown table: a row per ``(name, {method: Config})``, a column per method;
    ``cell(cfgs, method)`` gives the text, ``extra`` more ``(name, cells)`` rows."""
    lines = [f"**{title}**", "", f"| {label} | " + " | ".join(methods) + " |"]
    lines.append("|---" * (len(methods) + 1) + "|")
    for name, cells in [(n, [cell(c, m) for m in methods]) for n, c in rows] + list(extra):
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sides", type=int, nargs="+", default=list(SIDES))
    parser.add_argument("--motions", nargs="+", default=list(MOTIONS), choices=MOTIONS)
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument(
        "--k-motion", default="affine", choices=MOTIONS, help="motion of the K sweep"
    )
    parser.add_argument("--n-side", type=int, default=128, help="template side of the N sweep")
    parser.add_argument("--iters", type=int, nargs=2, default=[5, 25], metavar=("J1", "J2"))
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--min-seconds", type=float, default=0.1, help="least time per sample")
    parser.add_argument("--workers", type=int, default=2, help="threads compiling ahead")
    parser.add_argument("--quick", action="store_true", help="smoke run: sides 32 64, affine only")
    args = parser.parse_args(argv)
    if args.quick:
        args.sides, args.motions, args.n_side = [32, 64], [args.k_motion], 64
        args.iters, args.repeats, args.min_seconds = [2, 12], 5, 0.05
    j1, j2 = args.iters
    if not 0 <= j1 < j2:
        parser.error("--iters needs 0 <= J1 < J2")

    import jax
    import jax.numpy as jnp

    import ecc_jax as ej

    print(
        f"# ecc_jax {ej.__version__}, jax {jax.__version__} ({jax.default_backend()}: "
        f"{jax.devices()[0].device_kind}), numpy {np.__version__}, Python "
        f"{platform.python_version()}; {os.cpu_count()} CPUs, {cpu_model()}; "
        f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', '(unset)')}"
    )
    print(
        f"# float32, single pair, bilinear, no blur, single scale; per-iteration = "
        f"(T({j2}) - T({j1})) / {j2 - j1}, T = median of {args.repeats} samples "
        f"(>= {args.min_seconds} s each)"
    )

    A = true_homography()
    pairs = {}
    configs: dict[tuple[int, str, str], Config] = {}
    wanted = [(s, args.k_motion) for s in args.sides]
    wanted += [(args.n_side, m) for m in args.motions if (args.n_side, m) not in wanted]
    for side, motion in wanted:
        if side not in pairs:
            pairs[side] = tuple(jax.device_put(jnp.asarray(a)) for a in make_pair(side, A))
        for method in args.methods:
            n = ej.get_motion(motion).n_params
            configs[side, motion, method] = Config(side, motion, method, n)

    start = time.perf_counter()
    jobs = [(cfg, j) for cfg in configs.values() for j in (j1, j2)]
    with ThreadPoolExecutor(args.workers) as pool:
        compiled = list(pool.map(lambda job: compile_config(*job, pairs[job[0].side]), jobs))
    for (cfg, j), f in zip(jobs, compiled, strict=True):
        cfg.compiled[j] = f
    print(f"# compiled {len(jobs)} functions in {time.perf_counter() - start:.0f} s", flush=True)
    for cfg, j in jobs:
        check_and_calibrate(cfg, j, pairs[cfg.side], args.min_seconds)

    load = os.getloadavg()[0]
    start = time.perf_counter()
    for r in range(args.repeats):
        for cfg in configs.values():
            for j in (j1, j2):
                sample(cfg, j, pairs[cfg.side])
        elapsed = time.perf_counter() - start
        print(f"# round {r + 1}/{args.repeats} done, {elapsed:.0f} s", file=sys.stderr, flush=True)
    print(
        f"# timed {args.repeats} rounds in {time.perf_counter() - start:.0f} s; 1-min load "
        f"average {load:.1f} before, {os.getloadavg()[0]:.1f} after\n"
    )

    # --- raw table
    print(
        f"| K | side | motion | N | method | T({j1}) ms | T({j2}) ms | us/iter | spread us "
        "| fixed us | ok |"
    )
    print("|---" * 11 + "|")
    for cfg in configs.values():
        print(
            f"| {cfg.pixels} | {cfg.side} | {cfg.motion} | {cfg.n_params} | {cfg.method} "
            f"| {1e3 * cfg.median(j1):.3f} | {1e3 * cfg.median(j2):.3f} "
            f"| {us(cfg.per_iteration(j1, j2))} | {us(cfg.spread(j1, j2))} "
            f"| {us(cfg.fixed(j1, j2))} | {'yes' if cfg.ok else 'NO'} |"
        )
    print()

    methods = args.methods
    base = "fa-ecc" if "fa-ecc" in methods else methods[0]
    k_rows = [
        (f"{s}x{s} = {s * s}", {m: configs[s, args.k_motion, m] for m in methods})
        for s in args.sides
    ]
    n_rows = [
        (f"{m} ({ej.get_motion(m).n_params})", {me: configs[args.n_side, m, me] for me in methods})
        for m in args.motions
    ]

    def flag(*cfgs) -> str:
        return "" if all(c.ok for c in cfgs) else " (!)"

    def per_iter(cfgs, m) -> str:
        return us(cfgs[m].per_iteration(j1, j2)) + flag(cfgs[m])

    def relative(cfgs, m) -> str:
        ratio = cfgs[m].per_iteration(j1, j2) / cfgs[base].per_iteration(j1, j2)
        return f"{ratio:.2f}" + flag(cfgs[m], cfgs[base])

    def fixed(cfgs, m) -> str:
        return us(cfgs[m].fixed(j1, j2)) + flag(cfgs[m])

    def slopes(rows, x) -> list[str]:
        def slope(m):
            xs = [x(c[m]) for _, c in rows]
            return loglog_slope(xs, [c[m].per_iteration(j1, j2) for _, c in rows])

        return [f"{slope(m):.2f}" for m in methods]

    k_title = f"{args.k_motion} (N = {ej.get_motion(args.k_motion).n_params})"
    n_title = f"{args.n_side}x{args.n_side} (K = {args.n_side**2})"
    k_slope = [("log-log slope vs K", slopes(k_rows, lambda c: c.pixels))]
    n_slope = [("log-log slope vs N", slopes(n_rows, lambda c: c.n_params))]
    tables = [
        (f"Per-iteration time (us) against K, {k_title}", "K", k_rows, per_iter, k_slope),
        (f"Relative to {base}, against K", "K", k_rows, relative, ()),
        (f"Per-iteration time (us) against N, {n_title}", "motion (N)", n_rows, per_iter, n_slope),
        (f"Relative to {base}, against N", "motion (N)", n_rows, relative, ()),
        (f"Fixed cost per call (us) against K, {k_title}", "K", k_rows, fixed, ()),
        (f"Fixed cost per call (us) against N, {n_title}", "motion (N)", n_rows, fixed, ()),
    ]
    for title, label, rows, cell, extra in tables:
        print(pivot(title, label, rows, methods, cell, extra))
    if not all(c.ok for c in configs.values()):
        print("(!): a call did not end with status MAX_ITERS after exactly j iterations")
    return 0


if __name__ == "__main__":
    sys.exit(main())
