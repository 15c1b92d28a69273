"""Pyramid convergence: ``ej.align(levels=3)`` against ``cv2.findTransformECCMultiScale``.

The protocol of Evangelidis & Psarakis (2008), Sec. IV-A, on scikit-image's ``camera``
(512x512, 8-bit) instead of "Takeo":

* The target area is a 100x100 square at a random integer position ``x0`` (its top-left
  pixel, drawn from ``[150, 262)`` on both axes, the ``paper`` workload of
  ``bench_opencv.py``). Its three corners ``x_1 = (0, 0)``, ``x_2 = (99, 0)`` and
  ``x_3 = (0, 99)`` (template coordinates) are moved to ``x0 + x_i + n_i`` with
  ``n_i ~ N(0, sigma_p^2 I)``; the affine warp ``p_r`` mapping ``x_i`` to the moved points is
  the true warp. The reference (the template, ``I_r``) is the camera image sampled at
  ``p_r`` over the 100x100 grid (bilinear); the warped image ``I_w`` is the whole camera
  image. (A draw whose warped target area leaves the image is drawn again.)
* Independent Gaussian noise of ``sigma_i`` = 8 grey levels is added to both images, which
  are then rounded and clipped to 0..255: ``findTransformECCMultiScale`` converts its
  inputs to 8 bits, so both libraries get the same 8-bit-valued float32 images.
* Every method starts at ``p_0`` = identity plus the translation ``x0`` (the target area's
  position) and gets the same budget and stopping rule on every pyramid level: at most
  ``--iters`` (50) iterations, stopping when ``|rho_j - rho_(j-1)| < --eps`` (OpenCV's
  ``TERM_CRITERIA_EPS``; ecc_jax ``rho_tol=eps, tol=0``; ``--eps -1``: always ``--iters``).
* Error: eq. (27) of the paper, ``e = (1/6) sum_i ||phi(x_i; p_r) - phi(x_i; p)||^2`` over
  the three points (the mean squared coordinate error, px^2). A run converges when
  ``e <= 1 px^2`` (T_MSD); PoC is the percentage of converged runs. A run that raises
  (OpenCV) or ends with status NONFINITE, DEGENERATE or NO_OVERLAP (ecc_jax) has not
  converged ("errors" column).

Methods, all affine, on the same pairs in the same run: ``ej.align(levels=3)`` and
``cv2.findTransformECCMultiScale`` (``nlevels=3``), and the single-scale reference rows
``ej.align(levels=1)`` and ``cv2.findTransformECC``. Prefilter (``--prefilter``): ``none``
(default; OpenCV ``gaussFiltSize`` 0 / 1, ecc_jax ``blur_sigma=0``) or ``opencv``
(OpenCV's default 5x5 binomial kernel, ``gaussFiltSize=5``, variance 1 px^2; ecc_jax
``blur_sigma=1.0``), applied on every level.

Time per pair: ecc_jax runs ``jax.jit(ej.align_batch)`` (default ``--path``; on the CPU a
``lax.map`` over the pairs) or ``jax.jit(jax.vmap(ej.align))``, float32, compiled ahead
(not timed) with the inputs already on the device; OpenCV is a Python loop over the same
float32 pairs. Pairs are processed in chunks of ``--chunk``; each time is the median over
``--repeats`` passes over all pairs (the first pass gives the results), divided by the
number of pairs. The ratio is ecc_jax's time over OpenCV's at the same number of levels.

Run: ``python benchmarks/bench_pyramid.py`` (500 trials per sigma_p; ``--quick`` for a smoke
run, ``--trials N``, ``--seed S``, ``--prefilter opencv``).
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from dataclasses import dataclass, field
from functools import partial

import numpy as np
from bench_opencv import format_header, format_row, grey, translation

SIDE = 100  # template side (px)
POINTS = np.array([[0.0, 0.0], [SIDE - 1.0, 0.0], [0.0, SIDE - 1.0]])  # x_1, x_2, x_3
POSITION = (150, 512 - SIDE - 150)  # x0 range (top-left of the target area), [lo, hi)
T_MSD = 1.0  # convergence threshold on eq. (27), px^2
PREFILTERS = {"none": (0, 0.0), "opencv": (5, 1.0)}  # OpenCV gaussFiltSize, ecc_jax blur_sigma


@dataclass(frozen=True)
class Method:
    label: str
    library: str  # "ecc_jax" or "OpenCV"
    levels: int


METHODS = (
    Method("ej.align(levels=3)", "ecc_jax", 3),
    Method("cv2.findTransformECCMultiScale(nlevels=3)", "OpenCV", 3),
    Method("ej.align(levels=1)", "ecc_jax", 1),
    Method("cv2.findTransformECC", "OpenCV", 1),
)


@dataclass
class Tally:
    """Per method and sigma_p: eq. (27) errors (inf for a failed run), failures, seconds."""

    errors: list = field(default_factory=list)
    failures: int = 0
    seconds: list = field(default_factory=list)  # per pass, summed over the chunks


def affine_from_points(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The 3x3 affine warp mapping the three points ``src`` (3, 2) onto ``dst`` (3, 2)."""
    X = np.column_stack([src, np.ones(3)])  # rows (x, y, 1)
    W = np.eye(3)
    W[:2] = np.linalg.solve(X, dst).T
    return W


def apply(W: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Warps (..., 3, 3) applied to points (K, 2): (..., K, 2)."""
    h = np.einsum("...ij,kj->...ki", W, np.column_stack([points, np.ones(len(points))]))
    return h[..., :2] / h[..., 2:]


def eq27_error(warps: np.ndarray, truths: np.ndarray) -> np.ndarray:
    """Eq. (27): (1/6) sum over the three points of the squared distance (px^2); inf for NaN."""
    e = ((apply(warps, POINTS) - apply(truths, POINTS)) ** 2).sum(axis=(-2, -1)) / 6
    return np.where(np.isfinite(e), e, np.inf)


def to_8bit(x: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(x), 0, 255).astype(np.float32)


def make_pairs(src: np.ndarray, n: int, sigma_p: float, sigma_i: float, rng):
    """``n`` pairs of the protocol: templates (n, 100, 100), images (n, H, W) (float32,
    8-bit values), inits and true warps (n, 3, 3)."""
    import jax
    import jax.numpy as jnp

    import ecc_jax as ej

    H, W = src.shape
    corners = np.array([[0.0, 0.0], [SIDE - 1.0, 0.0], [0.0, SIDE - 1.0], [SIDE - 1.0] * 2])
    inits, truths = [], []
    while len(truths) < n:
        x0 = rng.integers(*POSITION, 2).astype(float)
        truth = affine_from_points(POINTS, x0 + POINTS + rng.normal(0.0, sigma_p, (3, 2)))
        c = apply(truth, corners)
        if np.all((c >= 0) & (c <= (W - 1, H - 1))):  # the warped target area lies inside
            inits.append(translation(*x0))
            truths.append(truth)
    sample = jax.jit(jax.vmap(lambda w: ej.warp_image(jnp.asarray(src), w, (SIDE, SIDE))))
    clean = np.asarray(sample(jnp.asarray(np.stack(truths), jnp.float32)), np.float64)
    templates = to_8bit(clean + rng.normal(0.0, sigma_i, clean.shape))
    images = to_8bit(src + rng.normal(0.0, sigma_i, (n, H, W)))
    return templates, images, np.stack(inits), np.stack(truths)


def opencv_run(method: Method, templates, images, inits, *, iters: int, eps: float, gauss: int):
    """OpenCV over the pairs: warps (n, 3, 3), NaN where it raised."""
    import cv2

    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, iters, eps)
    if method.levels > 1:
        params = cv2.ECCParameters()
        params.motionType = cv2.MOTION_AFFINE
        params.nlevels = method.levels
        params.criteria = criteria
        params.gaussFiltSize = gauss
        params.interpolation = cv2.INTER_LINEAR

        def find(t, i, w):
            return cv2.findTransformECCMultiScale(t, i, w, params)
    else:

        def find(t, i, w):
            return cv2.findTransformECC(t, i, w, cv2.MOTION_AFFINE, criteria, None, max(gauss, 1))

    warps = np.full((len(templates), 3, 3), np.nan)
    for k, (t, i, w) in enumerate(zip(templates, images, inits, strict=True)):
        try:
            _, Wk = find(t, i, w[:2].astype(np.float32))
        except cv2.error:
            continue
        warps[k, :2], warps[k, 2] = Wk[:2], (0.0, 0.0, 1.0)
    return warps


def ecc_jax_fn(levels: int, iters: int, eps: float, blur_sigma: float, path: str):
    """The jitted batched alignment (templates, images, inits) -> Alignment."""
    import jax

    import ecc_jax as ej

    options = dict(
        motion="affine",
        levels=levels,
        max_iters=iters,
        tol=0.0,
        rho_tol=eps if eps >= 0 else None,
        blur_sigma=blur_sigma,
    )
    if path == "vmap":
        return jax.jit(jax.vmap(lambda t, i, w: ej.align(t, i, init=w, **options)))
    return jax.jit(lambda t, i, w: ej.align_batch(t, i, init=w, **options))


def timed(call, repeats: int):
    """(the first call's result, the time of each of ``repeats`` calls in s)."""
    result, seconds = None, []
    for r in range(repeats):
        t0 = time.perf_counter()
        out = call()
        seconds.append(time.perf_counter() - t0)
        result = out if r == 0 else result
    return result, seconds


def run_method(m: Method, pairs, args, compiled: dict):
    """One method on one chunk of pairs: (warps (n, 3, 3), failed (n,), seconds per repeat)."""
    import jax
    import jax.numpy as jnp

    import ecc_jax as ej

    templates, images, inits = pairs
    gauss, blur_sigma = PREFILTERS[args.prefilter]
    if m.library == "OpenCV":
        run = partial(opencv_run, m, iters=args.iters, eps=args.eps, gauss=gauss)
        run(templates[:1], images[:1], inits[:1])  # warm-up, untimed
        warps, seconds = timed(lambda: run(templates, images, inits), args.repeats)
        return warps, ~np.all(np.isfinite(warps), axis=(1, 2)), seconds
    device_args = [jax.device_put(jnp.asarray(a, jnp.float32)) for a in pairs]
    key = (m.levels, len(templates))
    if key not in compiled:  # compiled ahead, not timed
        fn = ecc_jax_fn(m.levels, args.iters, args.eps, blur_sigma, args.path)
        compiled[key] = fn.lower(*device_args).compile()
    f = compiled[key]
    res, seconds = timed(lambda: jax.block_until_ready(f(*device_args)), args.repeats)
    warps = np.asarray(res.warp, np.float64)
    failed = ~ej.Status.ok(np.asarray(res.status))
    return warps, failed | ~np.all(np.isfinite(warps), axis=(1, 2)), seconds


def run_sigma(sigma_p: float, args, src, compiled: dict) -> dict[str, Tally]:
    """All methods on ``args.trials`` pairs at ``sigma_p``, ``args.chunk`` pairs at a time."""
    rng = np.random.default_rng([args.seed, round(1000 * sigma_p)])
    tallies = {m.label: Tally(seconds=[0.0] * args.repeats) for m in METHODS}
    for start in range(0, args.trials, args.chunk):
        n = min(args.chunk, args.trials - start)
        templates, images, inits, truths = make_pairs(src, n, sigma_p, args.sigma_i, rng)
        for m in METHODS:
            warps, failed, seconds = run_method(m, (templates, images, inits), args, compiled)
            tally = tallies[m.label]
            tally.seconds = [a + b for a, b in zip(tally.seconds, seconds, strict=True)]
            errors = eq27_error(warps, truths)
            errors[failed] = np.inf
            tally.errors.extend(errors.tolist())
            tally.failures += int(failed.sum())
    return tallies


def rows_for(sigma_p: float, tallies: dict[str, Tally], trials: int) -> list[dict]:
    opencv_ms = {
        m.levels: 1e3 * statistics.median(tallies[m.label].seconds) / trials
        for m in METHODS
        if m.library == "OpenCV"
    }
    rows = []
    for m in METHODS:
        tally = tallies[m.label]
        e = np.asarray(tally.errors)
        converged = e <= T_MSD
        ms = 1e3 * statistics.median(tally.seconds) / trials
        rows.append(
            dict(
                sigma_p=sigma_p,
                method=m.label,
                poc=100.0 * converged.mean(),
                median=float(np.median(e[converged])) if converged.any() else float("nan"),
                failures=tally.failures,
                ms=ms,
                ratio=ms / opencv_ms[m.levels],
            )
        )
    return rows


COLUMNS = (
    ("sigma_p", "sigma_p", "{:g}"),
    ("method", "method", "{}"),
    ("PoC %", "poc", "{:.1f}"),
    ("median e of converged (px^2)", "median", "{:.2e}"),
    ("errors", "failures", "{}"),
    ("ms/pair", "ms", "{:.2f}"),
    ("time / OpenCV", "ratio", "{:.2f}"),
)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--trials", type=int, default=500, help="pairs per sigma_p")
    parser.add_argument("--sigmas", type=float, nargs="+", default=[8.0, 12.0, 16.0])
    parser.add_argument("--sigma-i", type=float, default=8.0, help="intensity noise (grey levels)")
    parser.add_argument("--iters", type=int, default=50, help="iteration budget per level")
    parser.add_argument("--eps", type=float, default=1e-6, help="rho stop (-1: none)")
    parser.add_argument("--prefilter", choices=PREFILTERS, default="none")
    parser.add_argument("--path", choices=("align_batch", "vmap"), default="align_batch")
    parser.add_argument("--chunk", type=int, default=100, help="pairs generated and run at once")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="smoke run: 20 trials per sigma_p")
    args = parser.parse_args(argv)
    if args.quick:
        args.trials = min(args.trials, 20)
    if args.trials < 1 or args.chunk < 1 or args.repeats < 1:
        parser.error("--trials, --chunk and --repeats must be positive")

    import cv2
    import jax

    import ecc_jax as ej

    gauss, blur_sigma = PREFILTERS[args.prefilter]
    print(
        f"# ecc_jax {ej.__version__}, jax {jax.__version__} ({jax.default_backend()}: "
        f"{jax.devices()[0].device_kind}), OpenCV {cv2.__version__} "
        f"(cv2.getNumThreads() = {cv2.getNumThreads()}), numpy {np.__version__}, "
        f"Python {platform.python_version()}"
    )
    print(
        f"# camera 512x512, 100x100 target area, sigma_i = {args.sigma_i:g}, {args.trials} "
        f"trials per sigma_p, seed {args.seed}; affine, FA-ECC (ecc_jax float32, {args.path})"
    )
    print(
        f"# per level: <= {args.iters} iterations, stop at |d rho| < {args.eps:g}; prefilter "
        f"{args.prefilter} (gaussFiltSize {gauss}, blur_sigma {blur_sigma:g}); "
        f"converged: eq. (27) e <= {T_MSD:g} px^2"
    )
    src = grey("camera").astype(np.float32)
    compiled: dict = {}
    ours, theirs = METHODS[0].label, METHODS[1].label
    summary, behind = [], []
    print(format_header(COLUMNS), flush=True)
    for sigma_p in args.sigmas:
        tallies = run_sigma(sigma_p, args, src, compiled)
        for row in rows_for(sigma_p, tallies, args.trials):
            print(format_row(row, COLUMNS), flush=True)
        a = np.asarray(tallies[ours].errors) <= T_MSD
        b = np.asarray(tallies[theirs].errors) <= T_MSD
        if a.sum() < b.sum():
            behind.append(f"{sigma_p:g}")
        summary.append(
            f"#   sigma_p {sigma_p:g}: {a.sum()} vs {b.sum()} of {args.trials} converged; "
            f"only ecc_jax {(a & ~b).sum()}, only OpenCV {(b & ~a).sum()}"
        )
    verdict = "yes" if not behind else f"no (behind at sigma_p = {', '.join(behind)})"
    print(f"\n# {ours} converges at least as often as {theirs} at every sigma_p: {verdict}")
    print("\n".join(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
