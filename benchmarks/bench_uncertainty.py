"""Issue 21: the predicted covariance of the warp against Monte-Carlo, and the Cramér-Rao bound.

Part 1, Monte-Carlo. For each image x motion x method: ``--n`` realisations of the paper's
protocol (:func:`ecc_jax.experiments.make_pairs`: a 100x100 target, sigma_p = 2 px,
sigma_i = 8 grey levels of i.i.d. Gaussian noise on both images; true warps drawn as
translations, the paper's affine warps, or homographies through four perturbed corners),
aligned by ``ej.align_batch(..., uncertainty=True)`` with the paper's algorithm
(``levels=1, blur_sigma=0``) to convergence (``max_iters=100, tol=1e-6``). Over the runs
that converge to the true optimum (status CONVERGED and eq. 27's error below 0.1 px^2,
about 30 predicted variances for a homography: a run in another optimum is left out and
counted, not an error bar to check), the empirical
standard deviation of every parameter's error ``p - p_true`` is divided by the predicted
one (the root of the mean predicted variance, ``Alignment.covariance``); the table gives
the smallest and the largest ratio over the parameters, and the same ratio for the
corners (radial: the root mean square corner error over the root mean ``corner_std^2``).
Its sampling error is about ``1 / sqrt(2 n)`` (5% for n = 200).

Part 2, the Cramér-Rao bound of the paper's protocol (camera, affine, sigma_p = 2,
sigma_i = 8). With i.i.d. Gaussian noise of variance sigma^2 on both images, an unknown
scene (the template's noise-free intensities as nuisance parameters) and the gain and
bias unknown, the Fisher information of the warp parameters is
``G0^T P G0 / (2 sigma^2)``, where ``G0`` are the steepest-descent images of the
*noise-free* image at the true warp and ``P`` projects out the constant and the template
(:func:`ecc_jax.uncertainty.fit_sums` of the noise-free pair). The bound on eq. 27's
mean squared distance is ``1/6 sum_i tr(J_i CRB J_i^T)`` over the three points x_i, in dB
as the paper's figures, beside: the same figure of the predicted covariance, FA-ECC's MSD
after 15 iterations (the paper's Fig. 1(a) protocol) and at convergence, and the MSD of the
noise-free pairs (what interpolation alone costs).

Part 3, the cost: ``ej.align_batch`` (FA-ECC, affine, float32) with and without
``uncertainty=True`` on the paper's workload (B = 256 pairs of 100x100, 15 iterations)
and on a video-like one (B = 64 pairs of 256x256, 30 iterations), the two interleaved,
median of ``--repeats`` runs each after a compiling one.

Run: ``python benchmarks/bench_uncertainty.py`` (``--quick`` for a smoke run; ``--part``
picks one part).
"""

from __future__ import annotations

import argparse
import itertools
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import ecc_jax as ej  # noqa: E402
from ecc_jax import experiments as ex  # noqa: E402
from ecc_jax import uncertainty as un  # noqa: E402

IMAGES = ("camera", "astronaut", "coins")
MOTIONS = ("translation", "affine", "homography")
METHODS = ("fa-ecc", "ic-ecc", "fa-lk", "sic", "optimistix")
SIGMA_P, SIGMA_I, SIZE, T_MSD = 2.0, 8.0, 100, 1.0
T_SAME = 0.1  # px^2: eq. 27 error of a run that found the true optimum (not another one)
OPTIONS = dict(levels=1, blur_sigma=0.0, max_iters=100, tol=1e-6, uncertainty=True)


def grey(name: str) -> np.ndarray:
    """A ``skimage.data`` image as float64 grey levels 0..255."""
    from skimage import data

    img = getattr(data, name)()
    if img.ndim == 3:
        img = img[..., :3] @ np.array([0.299, 0.587, 0.114])
    return img.astype(np.float64)


def pairs_for(image: np.ndarray, motion: str, n: int, seed: int, sigma_i: float = SIGMA_I):
    return ex.make_pairs(
        jax.random.PRNGKey(seed), image, n, SIGMA_P, size=SIZE, sigma_i=sigma_i, motion=motion
    )


def eq27(warps, pairs: ex.Pairs) -> np.ndarray:
    """Eq. 27's error of every realisation (px^2)."""
    return np.asarray(
        jax.vmap(ex.point_errors, in_axes=(0, 0, None))(warps, pairs.warps, pairs.points)
    )


def monte_carlo(
    image: np.ndarray, motion: str, method: str, n: int, seed: int, from_truth: bool = False
) -> dict:
    """Part 1 of the module docstring for one cell; ``from_truth`` starts every run at its
    true warp instead of the protocol's initial one."""
    pairs = pairs_for(image, motion, n, seed)
    m = ej.get_motion(motion)
    start = time.perf_counter()
    init = pairs.warps if from_truth else pairs.init
    res = ej.align_batch(
        pairs.templates, pairs.images, init=init, motion=motion, method=method, **OPTIONS
    )
    jax.block_until_ready(res.params)
    seconds = time.perf_counter() - start
    ok = np.asarray(res.status == ej.Status.CONVERGED) & (eq27(res.warp, pairs) <= T_SAME)
    ok &= np.all(np.isfinite(np.asarray(res.covariance)), axis=(1, 2))
    err = np.asarray(res.params - jax.vmap(m.params)(pairs.warps))[ok]
    predicted = np.sqrt(np.diagonal(np.asarray(res.covariance)[ok], axis1=1, axis2=2).mean(0))
    ratio = err.std(axis=0, ddof=1) / predicted
    shape = (SIZE, SIZE)
    crn = un.corners(shape, jnp.float64)
    mapped = jax.vmap(lambda W: ej.apply_warp(W, crn))
    corner_err = np.asarray(mapped(res.warp) - mapped(pairs.warps))[ok]  # (k, 4, 2)
    corner_err = corner_err - corner_err.mean(axis=0)
    corner_ratio = np.sqrt((corner_err**2).sum(-1).mean(0)) / np.sqrt(
        (np.asarray(res.corner_std)[ok] ** 2).mean(0)
    )
    return {
        "used": int(ok.sum()),
        "n": n,
        "min": float(ratio.min()),
        "max": float(ratio.max()),
        "corner_min": float(corner_ratio.min()),
        "corner_max": float(corner_ratio.max()),
        "corner_std": float(np.sqrt((np.asarray(res.corner_std)[ok] ** 2).mean())),
        "seconds": seconds,
    }


def msd_db(e) -> float:
    return float(10 * np.log10(np.mean(e)))


def points_msd(motion, params, covariances, points) -> np.ndarray:
    """``1/6 sum_i tr(J_i Sigma J_i^T)`` per realisation: eq. 27's expectation (px^2)."""

    def one(p, cov):
        J = motion.jacobian(p, points)  # (3, 2, N)
        return jnp.einsum("kan,nm,kam->", J, cov, J) / 6

    return np.asarray(jax.vmap(one)(params, covariances))


def exact_crb(image: np.ndarray, warp, sigma: float, motion) -> jnp.ndarray:
    """The Cramér-Rao bound (N, N) of the warp parameters for one pair of the protocol.

    The data model is the protocol's own: the template is the noise-free image ``I0``
    (on the crop's pixel grid, unknown: nuisance parameters) sampled bilinearly at the
    warp, times a gain plus a bias (nuisance), plus noise; the image is ``I0`` plus
    noise; the noise i.i.d. N(0, sigma^2) on every pixel of both. With ``S`` the
    bilinear sampling matrix (template pixels x image pixels) and ``A = [dt/dp, t0, 1]``
    the template's derivatives with respect to the warp, the gain and the bias, the
    nuisance ``I0`` eliminates to the Fisher information ``A^T (I + S S^T)^-1 A /
    sigma^2``; its inverse's warp block is the bound. (Where ``A`` varies slowly over a
    pixel, ``S S^T`` acts as the identity and the bound is ``2 sigma^2 (G^T P G)^-1``.)
    The solve is conjugate gradients (``I + S S^T`` has eigenvalues in [1, 3]).
    """
    from ecc_jax.sampling import template_grid

    grid = template_grid((SIZE, SIZE), jnp.float64)
    p_true = motion.params(warp)
    h, w = image.shape

    def taps(p):  # the bilinear taps of the template's pixels: (index, weight) x 4
        x, y = ej.apply_warp(motion.matrix(p), grid).T
        x0, y0 = jnp.floor(x), jnp.floor(y)
        fx, fy = x - x0, y - y0
        corners = [(0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy))]
        corners += [(0, 1, (1 - fx) * fy), (1, 1, fx * fy)]
        inside = (x0 >= 0) & (y0 >= 0) & (x0 + 1 <= w - 1) & (y0 + 1 <= h - 1)
        return [
            (
                (jnp.clip(y0 + dy, 0, h - 1) * w + jnp.clip(x0 + dx, 0, w - 1)).astype(int),
                jnp.where(inside, wt, 0),
            )
            for dx, dy, wt in corners
        ]

    def sample(p, v):  # S(p) v: image pixels -> template pixels
        return sum(wt * v.ravel()[i] for i, wt in taps(p))

    def sample_t(u):  # S^T u: template pixels -> image pixels
        out = jnp.zeros(h * w, u.dtype)
        for i, wt in taps(p_true):
            out = out.at[i].add(wt * u)
        return out

    t0 = sample(p_true, image)
    G = jax.jacfwd(lambda p: sample(p, image))(p_true)  # (K, N)
    A = jnp.concatenate([G, t0[:, None], jnp.ones_like(t0)[:, None]], 1)

    def operator(u):
        return u + sample(p_true, sample_t(u))

    solve = jax.vmap(lambda b: jax.scipy.sparse.linalg.cg(operator, b, tol=1e-12, maxiter=200)[0])
    fisher = A.T @ solve(A.T).T / sigma**2
    N = motion.n_params
    return jnp.linalg.inv(fisher)[:N, :N]


def cramer_rao(image: np.ndarray, n: int, seed: int) -> dict:
    """Part 2 of the module docstring."""
    motion = ej.get_motion("affine")
    noisy = pairs_for(image, "affine", n, seed)
    clean = pairs_for(image, "affine", n, seed, sigma_i=0.0)  # the same warps, no noise
    true_params = jax.vmap(motion.params)(clean.warps)

    @jax.jit
    def smooth_bound(template, img, p):
        problem = un.problem(template[..., None], img[..., None])
        fisher = un.fit_sums(problem, motion, p, "linear", (SIZE, SIZE)).projected_gram
        return 2 * SIGMA_I**2 * jnp.linalg.inv(fisher)

    smooth = jax.vmap(smooth_bound)(clean.templates, clean.images, true_params)
    exact = jax.jit(
        lambda warps, img: jax.lax.map(
            lambda w: exact_crb(img, w, SIGMA_I, motion), warps, batch_size=8
        )
    )(clean.warps, jnp.asarray(clean.images[0]))
    points = noisy.points
    e15 = np.asarray(ex.errors(noisy, "fa-ecc", 15))[:, -1]
    conv = ej.align_batch(noisy.templates, noisy.images, init=noisy.init, **OPTIONS)
    e_conv = eq27(conv.warp, noisy)
    free = ej.align_batch(clean.templates, clean.images, init=clean.init, **OPTIONS)
    e_free = eq27(free.warp, clean)
    ok = (e15 <= T_MSD) & np.asarray(ej.Status.ok(conv.status)) & (e_conv <= T_MSD)
    err = np.asarray(conv.params - true_params)[ok]

    def std(cov):
        return np.sqrt(np.diagonal(np.asarray(cov)[ok], axis1=1, axis2=2).mean(0))

    return {
        "n": n,
        "used": int(ok.sum()),
        "crb_db": msd_db(points_msd(motion, true_params, exact, points)[ok]),
        "smooth_db": msd_db(points_msd(motion, true_params, smooth, points)[ok]),
        "predicted_db": msd_db(points_msd(motion, conv.params, conv.covariance, points)[ok]),
        "fa15_db": msd_db(e15[ok]),
        "converged_db": msd_db(e_conv[ok]),
        "noise_free_db": msd_db(e_free[ok]),
        "empirical_std": err.std(axis=0, ddof=1),
        "predicted_std": std(conv.covariance),
        "crb_std": std(exact),
        "smooth_std": std(smooth),
    }


def cost(repeats: int, seed: int) -> list[dict]:
    """Part 3 of the module docstring: ms per pair with and without the error bars."""
    rows = []
    for label, batch, size, iters in (("paper", 256, SIZE, 15), ("video", 64, 256, 30)):
        pairs = ex.make_pairs(
            jax.random.PRNGKey(seed), grey("camera"), batch, SIGMA_P, size=size, sigma_i=SIGMA_I
        )
        t, i = (np.asarray(a, np.float32) for a in (pairs.templates, pairs.images))
        init = np.asarray(pairs.init, np.float32)

        def run(on, t=t, i=i, init=init, iters=iters):
            res = ej.align_batch(t, i, init=init, max_iters=iters, tol=0.0, uncertainty=on)
            jax.block_until_ready(res.params)

        times = {False: [], True: []}
        for on in (False, True):
            run(on)  # compile
        for _ in range(repeats):
            for on in (False, True):
                start = time.perf_counter()
                run(on)
                times[on].append((time.perf_counter() - start) / batch * 1e3)
        off, on = (float(np.median(times[k])) for k in (False, True))
        rows.append({"workload": label, "batch": batch, "off_ms": off, "on_ms": on})
    return rows


def monte_carlo_table(args) -> tuple[float, float]:
    """Part 1's rows, printed as they come (optimistix also from the true warps); returns
    the smallest and largest ratio over the closed-form methods' parameters."""
    print("\nPart 1: empirical std / predicted std (per parameter: min..max; corners: min..max)")
    header = f"{'image':10s} {'motion':12s} {'method':16s} {'used':>8s} {'params':>13s}"
    print(header + f" {'corners':>13s} {'corner std px':>14s} {'s':>6s}")
    worst = [np.inf, -np.inf]
    images = {name: grey(name) for name in args.images}
    cells = itertools.product(args.images, args.motions, args.methods, (False, True))
    for name, motion, method, from_truth in cells:
        if from_truth and method != "optimistix":
            continue
        r = monte_carlo(images[name], motion, method, args.n, args.seed, from_truth)
        if method != "optimistix":
            worst = [min(worst[0], r["min"]), max(worst[1], r["max"])]
        label = method + (" @true" if from_truth else "")
        print(
            f"{name:10s} {motion:12s} {label:16s} {r['used']:>4d}/{r['n']:<3d} "
            f"{r['min']:6.3f}..{r['max']:5.3f} "
            f"{r['corner_min']:6.3f}..{r['corner_max']:5.3f} "
            f"{r['corner_std']:14.4f} {r['seconds']:6.1f}",
            flush=True,
        )
    return worst[0], worst[1]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=200, help="realisations per cell")
    parser.add_argument("--crb-n", type=int, default=1000, help="realisations for part 2")
    parser.add_argument("--images", nargs="+", default=list(IMAGES))
    parser.add_argument("--motions", nargs="+", default=list(MOTIONS), choices=MOTIONS)
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--part", choices=("1", "2", "3", "all"), default="all")
    parser.add_argument("--repeats", type=int, default=7, help="timed runs for part 3")
    parser.add_argument("--quick", action="store_true", help="a smoke run: n = 40, one image")
    args = parser.parse_args(argv)
    if args.quick:
        args.n, args.crb_n, args.images, args.repeats = 40, 100, args.images[:1], 1
    print(f"ecc_jax {ej.__version__}, jax {jax.__version__}, {jax.default_backend()}, float64")
    print(f"sigma_p = {SIGMA_P} px, sigma_i = {SIGMA_I}, {SIZE}x{SIZE} target, options {OPTIONS}")
    if args.part in ("1", "all"):
        worst = monte_carlo_table(args)
        print(f"every parameter, the closed-form methods: {worst[0]:.3f}..{worst[1]:.3f}")
    if args.part in ("2", "all"):
        print_cramer_rao(args)
    if args.part in ("3", "all"):
        print("\nPart 3: ms per pair, FA-ECC, affine, float32, fixed iterations")
        for r in cost(args.repeats, args.seed):
            print(
                f"  {r['workload']:6s} B = {r['batch']:3d}: off {r['off_ms']:7.3f}  "
                f"on {r['on_ms']:7.3f}  on/off {r['on_ms'] / r['off_ms']:.3f}"
            )
    return 0


def print_cramer_rao(args) -> None:
    """Part 2's table."""
    c = cramer_rao(grey("camera"), args.crb_n, args.seed)
    print(f"\nPart 2: the paper's protocol (camera, affine), {c['used']}/{c['n']} realisations")
    rows = [
        ("Cramer-Rao bound (exact)", c["crb_db"]),
        ("  smooth-image form 2 s^2 (G0^T P G0)^-1", c["smooth_db"]),
        ("predicted (Alignment.covariance)", c["predicted_db"]),
        ("FA-ECC, 15 iterations (Fig. 1a)", c["fa15_db"]),
        ("FA-ECC, converged", c["converged_db"]),
        ("FA-ECC, noise-free pairs", c["noise_free_db"]),
    ]
    for label, value in rows:
        print(f"  {label:48s} {value:7.2f} dB MSD")
    print("  per parameter std (a11 a12 tx a21 a22 ty):")
    for key in ("empirical_std", "predicted_std", "crb_std", "smooth_std"):
        print(f"    {key:14s} " + " ".join(f"{v:9.3g}" for v in c[key]))


if __name__ == "__main__":
    raise SystemExit(main())
