"""Issue 32: can an estimator reach the Cramér-Rao bound of the paper's protocol?

The protocol of ``bench_uncertainty.py``'s part 2 (camera, affine, a 100x100 target,
sigma_p = 2 px, i.i.d. Gaussian noise of ``sigma_i`` grey levels on both images), at
several ``sigma_i``. The bound (``bench_uncertainty.exact_crb``) treats the noise-free
scene ``I0`` as nuisance parameters. Three estimators, each on the same realisations:

* FA-ECC, the paper's algorithm to convergence (``levels=1, blur_sigma=0``);
* **ML**: the maximum-likelihood estimate of the warp, the gain and the bias with ``I0``
  eliminated. For a warp ``p`` the best ``I0`` leaves the profile criterion
  ``Q = r^T C^-1 r``, with ``r = T - alpha S(p) I - beta`` (``S`` the bilinear sampling
  matrix) and ``C = I + S S^T`` the covariance of ``r`` in units of the noise variance
  (``S S^T`` is a 3x3 stencil on the template grid,
  :func:`ecc_jax.sampling.interpolation.interpolation_covariance`). Its exact gradient is
  ``-2 A*^T C^-1 r`` with ``A*`` the derivatives of the model at the estimated scene
  ``I0* = I + alpha S^T C^-1 r`` (the envelope theorem), ``C^-1 r`` by preconditioned
  conjugate gradients. Gauss-Newton steps from FA-ECC's answer with the Hessian
  ``A*^T A*`` (``C`` acts as 2 on smooth columns) find ``grad Q = 0``;
* **oracle**: the same estimating equation with the derivatives of the *noise-free* scene
  (``A0^T C^-1 r = 0``), which no real estimator has: what whitening and the interpolant's
  exact derivative give once the derivatives carry no noise.

MSD is eq. 27's mean in dB re 1 px^2 over the realisations where all three converged
(error < 1 px^2). The reading goes into benchmarks/RESULTS.md (issue 32).

Run: ``python benchmarks/bench_bound.py`` (``--n 200 --sigmas 2 8 16``).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import bench_uncertainty as bu  # noqa: E402

import ecc_jax as ej  # noqa: E402
from ecc_jax import experiments as ex  # noqa: E402
from ecc_jax.sampling import sample, template_grid  # noqa: E402
from ecc_jax.sampling.interpolation import interpolation_covariance  # noqa: E402

SIZE, SIGMA_P = bu.SIZE, bu.SIGMA_P
OFFSETS = ((0, 1), (1, -1), (1, 0), (1, 1))  # the 3x3 stencil's neighbours, one of each pair
CG_ITERS, GN_ITERS = 8, 6  # enough: 15 and 15 change the MSD by < 0.05 dB


def shifted(a, dy: int, dx: int):
    """``a[y + dy, x + dx]`` over the (SIZE, SIZE) grid, zero outside."""
    padded = jnp.pad(a, ((1, 1), (1, 1)))
    return padded[1 + dy : 1 + dy + SIZE, 1 + dx : 1 + dx + SIZE]


def stencil(points, valid):
    """``S S^T`` between each template pixel and itself and its neighbours (OFFSETS)."""
    grid_points = points.reshape(SIZE, SIZE, 2)
    valid = valid.reshape(SIZE, SIZE)
    diagonal = interpolation_covariance(points, points, "linear").reshape(SIZE, SIZE)
    neighbours = []
    for dy, dx in OFFSETS:
        other = jnp.stack([shifted(grid_points[..., a], dy, dx) for a in (0, 1)], -1)
        c = interpolation_covariance(points, other.reshape(-1, 2), "linear")
        neighbours.append(jnp.where(valid & shifted(valid, dy, dx), c.reshape(SIZE, SIZE), 0))
    return diagonal, neighbours


def apply_c(diagonal, neighbours, u):
    """``(I + S S^T) u`` for u (SIZE, SIZE)."""
    out = (1 + diagonal) * u
    for (dy, dx), c in zip(OFFSETS, neighbours, strict=True):
        out = out + c * shifted(u, dy, dx) + shifted(c * u, -dy, -dx)
    return out


def solve_c(diagonal, neighbours, b):
    """``(I + S S^T)^-1 b`` by Jacobi-preconditioned conjugate gradients."""
    inverse_diagonal = 1 / (1 + diagonal)
    x = b * inverse_diagonal
    r = b - apply_c(diagonal, neighbours, x)
    z = r * inverse_diagonal
    d, rz = z, jnp.sum(r * z)
    for _ in range(CG_ITERS):
        cd = apply_c(diagonal, neighbours, d)
        step = rz / jnp.sum(d * cd)
        x, r = x + step * d, r - step * cd
        z = r * inverse_diagonal
        rz, previous = jnp.sum(r * z), rz
        d = z + rz / previous * d
    return x


def refine(template, image, clean, params, oracle: bool):
    """Gauss-Newton on the ML estimating equation from FA-ECC's ``params`` (module
    docstring); ``oracle`` takes the model's derivatives from the noise-free ``clean``."""
    motion, grid = ej.get_motion("affine"), template_grid((SIZE, SIZE), jnp.float64)
    t = template.ravel()

    def model(theta, scene):
        values, valid = sample(scene, ej.apply_warp(motion.matrix(theta[:6]), grid))
        return theta[6] * values + theta[7], valid

    s0, valid = model(jnp.concatenate([params, jnp.array([1.0, 0.0])]), image)
    fit = jnp.where(valid[:, None], jnp.stack([s0, jnp.ones_like(s0)], 1), 0)
    gain_bias = jnp.linalg.lstsq(fit, jnp.where(valid, t, 0))[0]
    theta = jnp.concatenate([params, gain_bias])
    for _ in range(GN_ITERS):
        theta = theta + _step(model, theta, t, image, clean, oracle)
    return theta[:6]


def _step(model, theta, t, image, clean, oracle: bool):
    """One Gauss-Newton update of ``theta`` (warp, gain, bias) on ``grad Q = 0``."""
    motion, grid = ej.get_motion("affine"), template_grid((SIZE, SIZE), jnp.float64)
    points = ej.apply_warp(motion.matrix(theta[:6]), grid)
    values, valid = model(theta, image)
    r = jnp.where(valid, t - values, 0)
    u = solve_c(*stencil(points, valid), r.reshape(SIZE, SIZE)).ravel()
    if oracle:
        scene = clean
    else:  # I0* = I + alpha S^T u
        _, transpose = jax.vjp(lambda img: sample(img, points)[0], image)
        scene = image + theta[6] * transpose(u)[0]
    A = jnp.where(valid[:, None], jax.jacfwd(lambda th: model(th, scene)[0])(theta), 0)
    return jnp.linalg.solve(A.T @ A, 2 * A.T @ u)


def row(sigma_i: float, n: int, seed: int) -> dict:
    """The bound and the three estimators' MSD (dB) at one noise level."""
    motion = ej.get_motion("affine")
    key = jax.random.PRNGKey(seed)
    noisy = ex.make_pairs(key, bu.grey("camera"), n, SIGMA_P, size=SIZE, sigma_i=sigma_i)
    clean = ex.make_pairs(key, bu.grey("camera"), n, SIGMA_P, size=SIZE, sigma_i=0.0)
    fa = ej.align_batch(
        noisy.templates,
        noisy.images,
        init=noisy.init,
        **ex.PAPER_ALGORITHM,
        max_iters=100,
        tol=1e-6,
    )
    start = jax.vmap(motion.params)(fa.warp)
    refined = {
        name: jax.jit(jax.vmap(lambda t, i, c, p, o=oracle: refine(t, i, c, p, o)))(
            noisy.templates, noisy.images, clean.images, start
        )
        for name, oracle in (("ml", False), ("oracle", True))
    }
    true = jax.vmap(motion.params)(clean.warps)
    bound = jax.jit(
        lambda warps, img: jax.lax.map(
            lambda w: bu.exact_crb(img, w, sigma_i, motion), warps, batch_size=8
        )
    )(clean.warps, jnp.asarray(clean.images[0]))
    errors = {"fa-ecc": bu.eq27(fa.warp, noisy)}
    errors |= {k: bu.eq27(jax.vmap(motion.matrix)(p), noisy) for k, p in refined.items()}
    ok = np.logical_and.reduce([e < bu.T_MSD for e in errors.values()])
    out = {k: bu.msd_db(e[ok]) for k, e in errors.items()}
    out["bound"] = bu.msd_db(bu.points_msd(motion, true, bound, noisy.points)[ok])
    return dict(sigma_i=sigma_i, used=int(ok.sum()), n=n, **out)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=200)
    parser.add_argument("--sigmas", type=float, nargs="+", default=[2.0, 8.0, 16.0])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print(f"# ecc_jax {ej.__version__}, jax {jax.__version__}; camera, affine, sigma_p = 2")
    columns = ("sigma_i", "used", "bound dB", "oracle dB", "ML dB", "FA-ECC dB")
    print("| " + " | ".join(columns) + " | ML - bound | FA-ECC - bound |")
    print("|---|---|---|---|---|---|---|---|")
    for sigma_i in args.sigmas:
        start = time.perf_counter()
        r = row(sigma_i, args.n, args.seed)
        print(
            f"| {sigma_i:g} | {r['used']}/{r['n']} | {r['bound']:.2f} | {r['oracle']:.2f} "
            f"| {r['ml']:.2f} | {r['fa-ecc']:.2f} | {r['ml'] - r['bound']:+.2f} "
            f"| {r['fa-ecc'] - r['bound']:+.2f} |",
            flush=True,
        )
        print(f"<!-- {time.perf_counter() - start:.0f} s -->", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
