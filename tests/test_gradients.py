"""Gradients: of ej.ecc in each argument, and through ej.align: implicit (the default)
against central finite differences, jvp against vjp, implicit against unrolled (which
gives the same alignment), memory independent of the iteration count, failed pairs, and
gradients through the pyramid with masks and colour.

Images are lightly blurred so the converged warp is a smooth function of them; the
alignments run to tol=1e-13 so finite differences see the solution, not the stopping rule.
"""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import OFFSET, make_pair

import ecc_jax as ej


def smooth_pair(motion):
    template, image, _ = make_pair(motion, noise=2.0)
    return np.asarray(ej.gaussian_blur(template, 1.0)), np.asarray(ej.gaussian_blur(image, 1.0))


def directions(template, image, seed=0):
    rng = np.random.default_rng(seed)
    return tuple(
        np.asarray(ej.gaussian_blur(rng.standard_normal(x.shape), 2.0)) for x in (template, image)
    )


def summary(res):
    """A scalar that mixes translation, linear part, projective part and rho."""
    return res.warp[0, 2] + 3 * res.warp[1, 0] - 50 * res.warp[2, 1] + 0.1 * res.rho


def check_against_finite_differences(f, template, image, rtol=1e-3):
    v = directions(template, image)
    _, jvp = jax.jit(lambda t, i, vt, vi: jax.jvp(f, (t, i), (vt, vi)))(template, image, *v)
    f = jax.jit(f)
    e = 1e-3
    plus = f(template + e * v[0], image + e * v[1])
    minus = f(template - e * v[0], image - e * v[1])
    np.testing.assert_allclose(jvp, (plus - minus) / (2 * e), rtol=rtol)


@pytest.mark.parametrize(
    ("method", "motion", "interpolation"),
    [
        ("fa-ecc", "affine", "linear"),
        pytest.param("fa-ecc", "homography", "linear", marks=pytest.mark.slow),
        pytest.param("ic-ecc", "homography", "linear", marks=pytest.mark.slow),
        ("fa-lk", "affine", "linear"),
        pytest.param("sic", "affine", "linear", marks=pytest.mark.slow),
        # Through the bilinear sampler autodiff sees no curvature inside a cell: the
        # optimistix method's Hessian needs the cubic sampler's second derivatives.
        pytest.param("optimistix", "homography", "cubic", marks=pytest.mark.slow),
    ],
)
def test_implicit_gradient_matches_finite_differences(method, motion, interpolation):
    template, image = smooth_pair(motion)
    run = partial(
        ej.align,
        motion=motion,
        method=method,
        init=OFFSET,
        max_iters=200,
        tol=1e-13,
        interpolation=interpolation,
    )
    check_against_finite_differences(lambda t, i: summary(run(t, i)), template, image)


@pytest.mark.slow
def test_jvp_and_vjp_agree_and_match_unrolled_at_convergence():
    template, image = smooth_pair("homography")
    v = directions(template, image)

    def f(t, i, adjoint):
        res = ej.align(
            t, i, motion="homography", init=OFFSET, max_iters=40, tol=0.0, adjoint=adjoint
        )
        return summary(res)

    implicit = partial(f, adjoint="implicit")
    _, jvp = jax.jvp(implicit, (template, image), v)
    grads = jax.grad(implicit, argnums=(0, 1))(template, image)
    vjp = jnp.sum(grads[0] * v[0]) + jnp.sum(grads[1] * v[1])
    np.testing.assert_allclose(jvp, vjp, rtol=1e-10)
    unrolled = jax.grad(partial(f, adjoint="unrolled"), argnums=(0, 1))(template, image)
    for g_implicit, g_unrolled in zip(grads, unrolled, strict=True):
        np.testing.assert_allclose(
            g_implicit, g_unrolled, rtol=1e-6, atol=1e-9 * abs(g_implicit).max()
        )


@pytest.mark.slow  # two programs compiled at two iteration counts: about 90 s on 2 cores
def test_implicit_memory_does_not_grow_with_the_iteration_count():
    template, image = smooth_pair("affine")

    def temp_bytes(max_iters):
        def loss(t):
            return summary(ej.align(t, image, init=OFFSET, max_iters=max_iters, tol=0.0))

        compiled = jax.jit(jax.grad(loss)).lower(template).compile()
        return compiled.memory_analysis().temp_size_in_bytes

    assert temp_bytes(500) <= temp_bytes(10)


def test_failed_pairs_keep_their_status_and_get_finite_gradients_under_vmap():
    template, image = smooth_pair("affine")
    templates = np.stack([template, np.full_like(template, 3.0), template])
    images = np.stack([image, image, image])
    inits = np.stack([OFFSET, OFFSET, OFFSET + [[0, 0, 500], [0, 0, 0], [0, 0, 0]]])

    def loss(t, i, w):
        res = ej.align(t, i, init=w, max_iters=30)
        return summary(res), res.status

    grads, status = jax.vmap(jax.grad(loss, has_aux=True))(templates, images, inits)
    np.testing.assert_array_equal(
        status, [ej.Status.CONVERGED, ej.Status.DEGENERATE, ej.Status.NO_OVERLAP]
    )
    assert np.isfinite(np.asarray(grads)).all()
    assert np.abs(np.asarray(grads[0])).max() > 0
    np.testing.assert_array_equal(grads[1:], 0)


def test_a_pair_that_ran_out_of_iterations_keeps_its_status_and_a_gradient():
    template, image = smooth_pair("affine")

    def loss(t):
        res = ej.align(t, image, init=OFFSET, max_iters=2, tol=0.0)
        return summary(res), res.status

    grad, status = jax.grad(loss, has_aux=True)(template)
    assert status == ej.Status.MAX_ITERS
    assert np.isfinite(np.asarray(grad)).all() and np.abs(np.asarray(grad)).max() > 0


@pytest.mark.slow
def test_gradient_through_pyramid_masks_and_colour():
    from skimage import data

    image = np.asarray(ej.gaussian_blur(data.astronaut()[100:228, 150:278].astype(float), 1.0))
    W = np.array([[1.02, 0.02, 31.2], [-0.02, 0.99, 27.1], [0, 0, 1]])
    template = np.asarray(ej.warp_image(image, W, (64, 64))) * [0.9, 1.1, 1.0] + [5, -3, 0]
    template = template + np.random.default_rng(1).normal(0, 2.0, template.shape)
    mask = np.ones((64, 64), bool)
    mask[5:20, 30:50] = False
    run = partial(ej.align, init=OFFSET, template_mask=mask, levels=2, max_iters=100, tol=1e-13)
    check_against_finite_differences(lambda t, i: summary(run(t, i)), template, image)


def test_ecc_is_differentiable_in_both_images_and_the_warp():
    template, image = smooth_pair("affine")
    # A generic warp: no sample on an integer coordinate, where bilinear sampling has a kink.
    W = (
        jnp.asarray(OFFSET)
        .at[:2]
        .add(np.random.default_rng(3).normal(0, [0.01, 0.01, 0.3], (2, 3)))
    )
    args = (jnp.asarray(template), jnp.asarray(image), W)
    grads = jax.grad(ej.ecc, argnums=(0, 1, 2))(*args)
    v_template, v_image = directions(template, image)
    dW = jnp.asarray(np.random.default_rng(2).normal(0, 1e-3, (3, 3))).at[2].set(0)
    e = 1e-4
    # Each argument on its own, so that an error in one gradient cannot hide in the sum.
    for k, d in enumerate((v_template, v_image, dW)):
        plus = [x + e * d if j == k else x for j, x in enumerate(args)]
        minus = [x - e * d if j == k else x for j, x in enumerate(args)]
        fd = (ej.ecc(*plus) - ej.ecc(*minus)) / (2 * e)
        assert abs(float(fd)) > 1e-6, k  # the direction changes rho
        np.testing.assert_allclose(jnp.sum(grads[k] * d), fd, rtol=1e-5, err_msg=str(k))


@pytest.mark.slow  # the unrolled adjoint is also checked against finite differences, faster,
# in test_custom_method.py
def test_unrolled_adjoint_gives_the_same_alignment_and_a_gradient():
    template, image, _ = make_pair()
    a = ej.align(template, image, init=OFFSET, max_iters=15)
    b = ej.align(template, image, init=OFFSET, max_iters=15, adjoint="unrolled")
    np.testing.assert_allclose(a.warp, b.warp, atol=1e-12)
    assert int(a.iterations) == int(b.iterations) and int(a.status) == int(b.status)

    def tx(t):
        return ej.align(t, image, init=OFFSET, max_iters=15, adjoint="unrolled").warp[0, 2]

    grad = np.asarray(jax.grad(tx)(jnp.asarray(template)))
    assert np.isfinite(grad).all() and np.abs(grad).max() > 0
