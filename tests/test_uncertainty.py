"""Error bars (issue 21): ``Alignment.covariance`` and ``corner_std`` with ``uncertainty=True``.

Their shapes and meaning on every method and motion, NaN on failures, jit / vmap /
align_batch, gradients untouched, the noise level recovered from the residual, and a
small Monte-Carlo check of the predicted standard deviations (the full one, 200
realisations per cell: benchmarks/bench_uncertainty.py and benchmarks/RESULTS.md).
"""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import real_image
from helpers import OFFSET, make_pair, slow_except
from skimage import data

import ecc_jax as ej
from ecc_jax import experiments as ex
from ecc_jax import sampling
from ecc_jax import uncertainty as un
from ecc_jax.sampling import gradient_noise_share, interpolation_variance
from ecc_jax.warps import MOTIONS


def noisy_pair(motion="affine", sigma=4.0, seed=0):
    """make_pair's pair with i.i.d. noise of ``sigma`` on both images."""
    template, image, W = make_pair(motion, noise=sigma, seed=seed)
    image = image + sigma * np.random.default_rng(seed + 1).standard_normal(image.shape)
    return template, image, W


def check_error_bars(res, n_params):
    cov, std = np.asarray(res.covariance), np.asarray(res.corner_std)
    assert cov.shape == (n_params, n_params) and std.shape == (4,)
    assert np.all(np.isfinite(cov)) and np.allclose(cov, cov.T)
    assert np.linalg.eigvalsh(cov).min() > 0
    assert np.all((std > 0) & (std < 1))


@pytest.mark.parametrize("method", slow_except({"fa-ecc", "fa-lk"}, sorted(ej.METHODS)))
def test_every_method_gets_the_same_estimate(method):
    template, image, _ = noisy_pair()
    ref = ej.align(template, image, init=OFFSET, uncertainty=True)
    res = ej.align(template, image, init=OFFSET, method=method, uncertainty=True)
    check_error_bars(res, 6)
    # one estimator at each method's own solution: the solutions differ by a fraction of a std
    np.testing.assert_allclose(res.corner_std, ref.corner_std, rtol=0.05)


@pytest.mark.parametrize("motion", MOTIONS)
def test_every_motion(motion):
    template, image, _ = noisy_pair(motion)
    res = ej.align(template, image, motion=motion, init=OFFSET, uncertainty=True)
    check_error_bars(res, ej.get_motion(motion).n_params)


def test_off_by_default_and_the_warp_unchanged():
    template, image, _ = noisy_pair()
    off = ej.align(template, image, init=OFFSET)
    on = ej.align(template, image, init=OFFSET, uncertainty=True)
    assert off.covariance is None and off.corner_std is None
    np.testing.assert_array_equal(off.warp, on.warp)


def test_corner_std_is_the_covariance_through_the_corners():
    template, image, _ = noisy_pair("homography")
    res = ej.align(template, image, motion="homography", init=OFFSET, uncertainty=True)
    motion = ej.get_motion("homography")
    corners = jnp.array([[0.0, 0.0], [63.0, 0.0], [0.0, 63.0], [63.0, 63.0]])
    J = jax.jacfwd(lambda p: ej.apply_warp(motion.matrix(p), corners))(res.params)  # (4, 2, N)
    cov = np.einsum("kan,nm,kbm->kab", J, res.covariance, J)
    np.testing.assert_allclose(res.corner_std, np.sqrt(np.trace(cov, axis1=1, axis2=2)), rtol=1e-10)


def test_noise_level_is_recovered_from_the_residual():
    sigma = 5.0
    template, image, W = noisy_pair(sigma=sigma)
    problem = un.problem(template[..., None], image[..., None])
    motion = ej.get_motion("affine")
    sums = un.fit_sums(problem, motion, motion.params(W), "linear", template.shape)
    assert abs(float(jnp.sqrt(un.noise_variance(sums))) / sigma - 1) < 0.05


def test_interpolation_variance():
    points = jnp.array([[3.0, 4.0], [3.5, 4.0], [3.5, 4.5], [3.25, 4.0]])
    np.testing.assert_allclose(
        interpolation_variance(points, "linear"), [1, 0.5, 0.25, 0.75**2 + 0.25**2]
    )
    assert float(interpolation_variance(points[:1], "cubic")[0]) == pytest.approx(1.0)


def test_fit_sums_against_dense_matrices():
    """The sandwich's sums against their definitions, with S, P and D formed densely by
    autodiff: ``G^T P D``, ``G^T P G`` and ``G^T P S S^T P G``."""
    image = real_image("coins", 20)
    motion = ej.get_motion("homography")
    W = np.array([[1.01, 0.03, 3.3], [-0.02, 0.98, 4.6], [1e-3, -5e-4, 1.0]])
    p = motion.params(jnp.asarray(W))
    template = np.asarray(ej.warp_image(image, W, (12, 12))) + 3.0 * np.cos(np.arange(144)).reshape(
        12, 12
    )
    problem = un.problem(template[..., None], image[..., None])
    sums = un.fit_sums(problem, motion, p, "linear", template.shape)

    grid = problem.grid
    points = ej.apply_warp(motion.matrix(p), grid)
    valid = np.asarray(sampling.sample(image, points)[1])
    S = jax.jacfwd(lambda img: sampling.sample(img, points)[0])(jnp.asarray(image)).reshape(144, -1)
    D = jax.jacfwd(lambda q: sampling.sample(image, ej.apply_warp(motion.matrix(q), grid))[0])(p)
    gx, gy = (sampling.sample(g, points)[0] for g in ej.image_gradients(image))
    G = jnp.einsum("ka,kan->kn", jnp.stack([gx, gy], 1), motion.jacobian(p, grid))
    S, D, G = (np.asarray(a)[valid] for a in (S, D, G))
    T = np.stack([np.ones(valid.sum()), template.ravel()[valid]], 1)
    P = np.eye(len(T)) - T @ np.linalg.solve(T.T @ T, T.T)
    np.testing.assert_allclose(sums.sensitivity, G.T @ P @ D, rtol=1e-9)
    np.testing.assert_allclose(sums.projected_gram, G.T @ P @ G, rtol=1e-9)
    np.testing.assert_allclose(sums.sampled_gram, G.T @ P @ S @ S.T @ P @ G, rtol=1e-9)
    assert not np.allclose(sums.sensitivity, sums.projected_gram, rtol=0.01)  # D is not G


@pytest.mark.parametrize("interpolation", ["linear", "cubic"])
def test_gradient_noise_share_against_monte_carlo(interpolation):
    """E[g d] of i.i.d. unit noise: ``g`` its sampled central-difference gradient, ``d``
    the interpolant's derivative, along each axis, at fractional points (sampling error
    about 0.007; a wrong tap weight or a missing other-axis factor is off by over 0.1)."""
    rng = np.random.default_rng(0)
    points = jnp.asarray(4 + rng.uniform(0, 1, (6, 2)))
    noise = jnp.asarray(rng.standard_normal((20000, 10, 10)))

    def sampled(plane, q):
        return sampling.sample(plane, q, interpolation=interpolation)[0]

    def products(n):
        g = jnp.stack([sampled(a, points) for a in ej.image_gradients(n)], 1)
        axes = [jnp.zeros_like(points).at[:, a].set(1) for a in (0, 1)]
        d = jnp.stack([jax.jvp(partial(sampled, n), (points,), (e,))[1] for e in axes], 1)
        return g * d  # (6, 2)

    measured = np.asarray(jax.vmap(products)(noise).mean(0))
    np.testing.assert_allclose(measured, gradient_noise_share(points, interpolation), atol=0.03)


def test_failures_give_nan():
    template, image, _ = noisy_pair()
    flat = ej.align(np.full_like(template, 7.0), image, init=OFFSET, uncertainty=True)
    outside = ej.align(
        template, image, init=OFFSET + [[0, 0, 500], [0, 0, 0], [0, 0, 0]], uncertainty=True
    )
    for res, status in ((flat, ej.Status.DEGENERATE), (outside, ej.Status.NO_OVERLAP)):
        assert res.status == status
        assert np.all(np.isnan(res.covariance)) and np.all(np.isnan(res.corner_std))


def test_jit_vmap_and_align_batch_agree_with_a_loop():
    pairs = [noisy_pair(seed=s) for s in range(3)]
    templates = np.stack([p[0] for p in pairs])
    images = np.stack([p[1] for p in pairs])
    options = dict(init=OFFSET, uncertainty=True)
    loop = [ej.align(t, i, **options) for t, i in zip(templates, images, strict=True)]
    batch = ej.align_batch(templates, images, **options)
    vmapped = jax.jit(jax.vmap(partial(ej.align, **options)))(templates, images)
    for res in (batch, vmapped):
        for k, single in enumerate(loop):
            np.testing.assert_allclose(res.covariance[k], single.covariance, rtol=1e-6)
            np.testing.assert_allclose(res.corner_std[k], single.corner_std, rtol=1e-6)


@pytest.mark.slow  # (two jax.grad compilations, about 90 s on 2 cores)
@pytest.mark.parametrize("adjoint", ["implicit", "unrolled"])
def test_gradients_are_unchanged(adjoint):
    template, image, _ = make_pair(size=32, noise=4.0)

    def loss(t, uncertainty):
        res = ej.align(
            t, image, init=OFFSET, max_iters=10, adjoint=adjoint, uncertainty=uncertainty
        )
        return jnp.sum(res.params[2:]) + jnp.sum(res.corner_std if uncertainty else 0.0)

    with_bars = jax.grad(loss)(template, True)
    without = jax.grad(loss)(template, False)
    np.testing.assert_allclose(with_bars, without, rtol=1e-8, atol=1e-12)


def test_make_pairs_draws_translations_and_homographies():
    image = real_image("camera", 160)
    for motion in ("translation", "homography"):
        pairs = ex.make_pairs(jax.random.PRNGKey(0), image, 3, 2.0, size=40, motion=motion)
        model = ej.get_motion(motion)
        refit = jax.vmap(lambda W, m=model: m.matrix(m.params(W)))(pairs.warps)
        np.testing.assert_allclose(refit, pairs.warps, atol=1e-12)  # members of the model
        assert not np.allclose(pairs.warps[0], pairs.init)


@pytest.mark.parametrize(
    "image, motion, method, n, band",
    [
        pytest.param("camera", "affine", "sic", 40, (0.6, 1.6), marks=pytest.mark.slow),
        pytest.param("camera", "homography", "fa-ecc", 40, (0.6, 1.6), marks=pytest.mark.slow),
        ("coins", "translation", "fa-ecc", 120, (0.83, 1.2)),
    ],
)
def test_monte_carlo_agrees_with_the_prediction(image, motion, method, n, band):
    """``n`` realisations of the paper's protocol (sigma_p = 2, sigma_i = 8): the empirical
    std of every parameter within ``band`` of the predicted (sampling error about
    ``1 / sqrt(2 n)``: 11% for 40, 6.5% for 120; the 200-realisation table is in
    benchmarks/RESULTS.md). Coins' sharp rims are where central differences and the
    interpolant's derivative part: with one for the other its ratio was 0.74-0.80."""
    image = getattr(data, image)()
    pairs = ex.make_pairs(jax.random.PRNGKey(1), image, n, 2.0, motion=motion)
    res = ej.align_batch(
        pairs.templates,
        pairs.images,
        init=pairs.init,
        motion=motion,
        method=method,
        levels=1,
        blur_sigma=0.0,
        max_iters=100,
        tol=1e-6,
        uncertainty=True,
    )
    used = np.asarray(res.converged)
    assert used.sum() >= 0.9 * n
    model = ej.get_motion(motion)
    err = np.asarray(res.params - jax.vmap(model.params)(pairs.warps))[used]
    predicted = np.diagonal(np.asarray(res.covariance)[used], axis1=1, axis2=2)
    ratio = err.std(axis=0, ddof=1) / np.sqrt(predicted.mean(0))
    assert np.all((ratio > band[0]) & (ratio < band[1])), ratio
