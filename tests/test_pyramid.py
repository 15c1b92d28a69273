"""Large motions: the coarse-to-fine pyramid and init="search" (global translation search).

The warp's scaling between levels is exact for every motion model; a coarse level's
alignment finds the scaled warp; levels=3 recovers affine warps that single scale misses;
init="search" recovers +-40 px translations of a 128x128 template in a 512x512 image.
"""

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import real_image
from helpers import OFFSET, SHAPE, make_pair, slow_except
from skimage import data

import ecc_jax as ej
from ecc_jax.warps import MOTIONS

WARPS = {  # template -> image warps, one per motion model
    "translation": [[1, 0, 31.3], [0, 1, 27.2], [0, 0, 1]],
    "euclidean": [[np.cos(0.1), -np.sin(0.1), 31.1], [np.sin(0.1), np.cos(0.1), 25.4], [0, 0, 1]],
    "similarity": [[1.05, -0.1, 30.9], [0.1, 1.05, 28.7], [0, 0, 1]],
    "affine": [[1.03, 0.02, 31.2], [-0.025, 0.98, 27.1], [0, 0, 1]],
    "homography": [[1.02, 0.02, 30.8], [-0.01, 0.99, 26.9], [2e-4, -1e-4, 1]],
}


@pytest.mark.parametrize("motion", sorted(MOTIONS))
def test_warp_scaling_is_exact_and_stays_in_the_model(motion):
    model, W = MOTIONS[motion], jnp.asarray(WARPS[motion], dtype=float)
    for s in (0.5, 0.25, 0.125):
        coarse = ej.scale_warp(W, s)
        np.testing.assert_allclose(model.matrix(model.params(coarse)), coarse, atol=1e-13)
        np.testing.assert_allclose(ej.scale_warp(coarse, 1 / s), W, atol=1e-12)
    # The scaled warp maps scaled points: S W x = W_s S x.
    x = jnp.asarray([[3.0, 4.0], [60.0, -7.0]])
    np.testing.assert_allclose(
        ej.apply_warp(ej.scale_warp(W, 0.5), 0.5 * x), 0.5 * ej.apply_warp(W, x), atol=1e-12
    )


def test_a_coarse_level_finds_the_scaled_warp():
    """pyramid_down's convention (x_fine = 2 x_coarse) and scale_warp agree on a real image.

    A Euclidean warp (the blur commutes with it) of a smooth image (no aliasing) makes the
    coarse problem exact; a half-pixel slip in the convention would cost 0.25 px or more.
    """
    image = np.asarray(ej.gaussian_blur(real_image("camera", 128), 2.0))
    W = jnp.asarray(WARPS["euclidean"])
    template = np.asarray(ej.warp_image(image, W, (64, 64)))
    coarse_t, _ = ej.pyramid_down(template)
    coarse_i, _ = ej.pyramid_down(image)
    interior = np.zeros((32, 32), bool)  # the template's blur saw its border: leave it out
    interior[3:-3, 3:-3] = True
    init = ej.scale_warp(jnp.asarray(OFFSET), 0.5)
    res = ej.align(
        coarse_t,
        coarse_i,
        motion="euclidean",
        init=init,
        template_mask=interior,
        max_iters=60,
        blur_sigma=0.0,  # the exact coarse problem
    )
    assert res.converged
    assert ej.corner_error(res.warp, ej.scale_warp(W, 0.5), (32, 32)) < 0.05


def perturbed_corner_pairs(n, sigma_p, seed=0, size=100):
    """The paper's protocol (Sec. IV-A): three corners of a target area of camera moved by
    N(0, sigma_p^2) define the affine warp; (templates, image, warps, init)."""
    rng = np.random.default_rng(seed)
    image = data.camera().astype(float)
    x0 = np.array([206.0, 206.0])
    corners = np.array([[0.0, 0], [size - 1, 0], [0, size - 1]])
    init = np.array([[1.0, 0, x0[0]], [0, 1, x0[1]], [0, 0, 1]])
    templates, warps = [], []
    for _ in range(n):
        moved = corners + x0 + sigma_p * rng.standard_normal((3, 2))
        A = np.linalg.solve(np.column_stack([corners, np.ones(3)]), moved).T
        W = np.vstack([A, [0, 0, 1]])
        templates.append(np.asarray(ej.warp_image(image, W, (size, size))))
        warps.append(W)
    return np.stack(templates), image, np.stack(warps), init


def test_three_levels_recover_affine_warps_that_single_scale_misses():
    n = 24
    templates, image, warps, init = perturbed_corner_pairs(n, sigma_p=18.0)
    images = np.broadcast_to(image, (n, *image.shape))
    single = ej.align_batch(templates, images, init=init, levels=1, blur_sigma=0.0, max_iters=50)
    pyramid = ej.align_batch(templates, images, init=init, levels=3, blur_sigma=0.0, max_iters=50)

    def recovered(res):
        return np.mean(np.asarray(ej.corner_error(res.warp, warps, (100, 100))) < 0.1)

    assert recovered(pyramid) >= 0.8 and recovered(single) <= recovered(pyramid) - 0.2, (
        recovered(single),
        recovered(pyramid),
    )


def test_per_level_statistics_and_budgets():
    template, image, W = make_pair("affine", size=64)
    res = ej.align(template, image, init=OFFSET, levels=3, max_iters=(3, 20, 40), tol=1e-6)
    assert res.level_iterations.shape == res.level_status.shape == res.level_rho.shape == (3,)
    assert int(res.level_iterations[0]) <= 3 and int(res.level_iterations[1]) <= 20
    assert int(res.level_iterations[-1]) == int(res.iterations)
    assert int(res.level_status[-1]) == int(res.status) == ej.Status.CONVERGED
    assert float(res.level_rho[-1]) == float(res.rho)
    assert int(res.level_status[0]) == ej.Status.MAX_ITERS  # 3 iterations were not enough
    assert ej.corner_error(res.warp, W, SHAPE) < 0.02


@pytest.mark.parametrize(
    "method", slow_except(set(ej.METHODS) - {"optimistix"}, sorted(ej.METHODS))
)
def test_every_method_runs_on_the_pyramid(method):
    template, image, W = make_pair("homography", size=64, gain=1.1, bias=5.0)
    res = ej.align(
        template, image, motion="homography", method=method, init=OFFSET, levels=2, max_iters=40
    )
    assert res.converged, ej.Status.describe(res.status)
    assert ej.corner_error(res.warp, W, SHAPE) < 0.02


# ----------------------------------------------------------------------------- init="search"
def search_pairs(n, seed=0, size=128):
    """Templates of camera (512x512) at +-40 px from the centre, mildly affine, noisy."""
    rng = np.random.default_rng(seed)
    image = data.camera().astype(float)
    centre = (512 - size) / 2
    templates, warps = [], []
    for _ in range(n):
        A = np.eye(2) + rng.uniform(-0.02, 0.02, (2, 2))
        t = centre + rng.uniform(-40, 40, 2)
        W = np.vstack([np.column_stack([A, t]), [0, 0, 1]])
        template = np.asarray(ej.warp_image(image, W, (size, size)))
        templates.append(template + 3.0 * rng.standard_normal(template.shape))
        warps.append(W)
    return np.stack(templates), image, np.stack(warps)


@pytest.mark.slow
def test_search_recovers_large_translations():
    n = 100
    templates, image, warps = search_pairs(n)
    images = np.broadcast_to(image, (n, *image.shape))
    res = ej.align_batch(templates, images, init="search", max_iters=30)
    errors = np.asarray(ej.corner_error(res.warp, warps, (128, 128)))
    ok = np.asarray(res.converged) & (errors < 0.1)
    assert np.mean(ok) >= 0.99, np.mean(ok)
    # Without the search, from the image centre, most of them fail.
    centred = np.array([[1.0, 0, 192], [0, 1, 192], [0, 0, 1]])
    plain = ej.align_batch(templates[:20], images[:20], init=centred, max_iters=30)
    lost = np.asarray(ej.corner_error(plain.warp, warps[:20], (128, 128))) > 1
    assert np.mean(lost) > 0.5


def test_search_with_masks_colour_and_pyramid():
    image = data.astronaut().astype(float)[::2, ::2]  # 256x256x3
    W = np.array([[1.01, 0.01, 97.3], [-0.01, 0.99, 61.8], [0, 0, 1]])
    template = np.array(ej.warp_image(image, W, (64, 64)))
    template_mask = np.ones((64, 64), bool)
    template_mask[:20, :20] = False
    template[:20, :20] = 0.0  # hidden by the mask
    for levels in (1, 2):
        res = ej.align(template, image, init="search", template_mask=template_mask, levels=levels)
        assert res.converged and ej.corner_error(res.warp, W, SHAPE) < 0.05, levels
