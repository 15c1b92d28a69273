"""ej.align end to end: recovery on real images, termination, history, status, masks, colour,
batches, dtypes and input errors."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import real_image

import ecc_jax as ej
from ecc_jax.warps import MOTIONS

OFFSET = np.array([[1.0, 0, 30.0], [0, 1.0, 28.0], [0, 0, 1.0]])  # template sits inside the image
TRUE = {
    "translation": [[1, 0, 1.3], [0, 1, -0.8], [0, 0, 1]],
    "euclidean": [
        [np.cos(0.03), -np.sin(0.03), 1.1],
        [np.sin(0.03), np.cos(0.03), -0.6],
        [0, 0, 1],
    ],
    "similarity": [[1.02, -0.03, 0.9], [0.03, 1.02, 0.7], [0, 0, 1]],
    "affine": [[1.03, 0.02, 1.2], [-0.025, 0.98, -0.9], [0, 0, 1]],
    "homography": [[1.02, 0.02, 0.8], [-0.01, 0.99, -1.1], [2e-4, -1e-4, 1]],
}


def true_warp(motion):
    return OFFSET @ np.asarray(TRUE[motion], dtype=float)


def make_pair(motion="affine", name="camera", size=64, gain=1.0, bias=0.0, noise=0.0, seed=0):
    """(template, image, true warp): the template is the image sampled at the true warp."""
    image = real_image(name, 128)
    W = true_warp(motion)
    template = np.asarray(ej.warp_image(image, W, (size, size))) * gain + bias
    template = template + noise * np.random.default_rng(seed).standard_normal(template.shape)
    return template, image, W


def corner_error(W1, W2, size=64):
    corners = jnp.asarray([[0.0, 0], [size - 1, 0], [0, size - 1], [size - 1, size - 1]])
    return float(
        jnp.max(jnp.linalg.norm(ej.apply_warp(W1, corners) - ej.apply_warp(W2, corners), axis=1))
    )


@pytest.mark.parametrize("method", sorted(ej.METHODS))
@pytest.mark.parametrize("motion", sorted(MOTIONS))
def test_recovers_known_warps(method, motion):
    template, image, W = make_pair(motion, gain=0.8, bias=12.0)
    res = ej.align(template, image, motion=motion, method=method, init=OFFSET, max_iters=60)
    assert res.status == ej.Status.CONVERGED, ej.Status.describe(res.status)
    assert bool(res.converged)
    assert corner_error(res.warp, W) < 0.02
    assert float(res.rho) > 0.9999
    np.testing.assert_allclose(res.warp, MOTIONS[motion].matrix(res.params))


@pytest.mark.parametrize("name", ["astronaut", "coins", "brick", "text"])
def test_recovers_affine_on_more_images_with_noise(name):
    template, image, W = make_pair("affine", name=name, gain=1.3, bias=-20.0, noise=2.0)
    res = ej.align(template, image, init=OFFSET, max_iters=60)
    assert res.converged
    assert corner_error(res.warp, W) < 0.1


def test_tol_zero_runs_exactly_max_iters():
    template, image, _ = make_pair()
    res = ej.align(template, image, init=OFFSET, max_iters=7, tol=0.0)
    assert int(res.iterations) == 7
    assert res.status == ej.Status.MAX_ITERS and not bool(res.converged)


def test_tol_and_rho_tol_stop_earlier():
    template, image, _ = make_pair()
    loose = ej.align(template, image, init=OFFSET, max_iters=50, tol=1e-1)
    tight = ej.align(template, image, init=OFFSET, max_iters=50, tol=1e-8)
    by_rho = ej.align(template, image, init=OFFSET, max_iters=50, tol=0.0, rho_tol=1e-3)
    assert loose.converged and int(loose.iterations) < int(tight.iterations)
    assert by_rho.converged and int(by_rho.iterations) < 50


def test_history_records_every_iteration():
    template, image, W = make_pair()
    res = ej.align(template, image, init=OFFSET, max_iters=20, history=True, levels=1)
    n = int(res.iterations)
    assert res.warps.shape == (21, 3, 3) and res.rhos.shape == (21,)
    np.testing.assert_allclose(res.warps[0], OFFSET)
    np.testing.assert_allclose(res.warps[n:], jnp.broadcast_to(res.warp, (21 - n, 3, 3)))
    np.testing.assert_allclose(res.rhos[n:], res.rho)
    for j in (0, 1, n // 2):
        np.testing.assert_allclose(res.rhos[j], ej.ecc(template, image, res.warps[j]), rtol=1e-10)
    errors = [corner_error(w, W) for w in res.warps[: n + 1]]
    assert errors[-1] < 0.02 < errors[0]
    assert np.all(np.diff(np.asarray(res.rhos[: n + 1])) > -1e-9)  # rho rises (near optimum)


def test_unrolled_adjoint_gives_the_same_answer_and_gradients():
    template, image, _ = make_pair()
    a = ej.align(template, image, init=OFFSET, max_iters=15)
    b = ej.align(template, image, init=OFFSET, max_iters=15, adjoint="unrolled")
    np.testing.assert_allclose(a.warp, b.warp, atol=1e-12)
    assert int(a.iterations) == int(b.iterations) and int(a.status) == int(b.status)

    def tx(t):
        return ej.align(t, image, init=OFFSET, max_iters=15, adjoint="unrolled").warp[0, 2]

    assert np.isfinite(np.asarray(jax.grad(tx)(jnp.asarray(template)))).all()


# ----------------------------------------------------------------------------- status codes
def test_status_codes_for_numerical_trouble():
    template, image, _ = make_pair()
    nan_image = image.copy()
    nan_image[40:60, 40:60] = np.nan
    cases = {
        "constant template": (np.full_like(template, 7.0), image, {}, ej.Status.DEGENERATE),
        "nan image": (template, nan_image, {}, ej.Status.NONFINITE),
        "empty mask": (
            template,
            image,
            {"template_mask": np.zeros_like(template, bool)},
            ej.Status.NO_OVERLAP,
        ),
        "outside": (
            template,
            image,
            {"init": OFFSET + [[0, 0, 500], [0, 0, 0], [0, 0, 0]]},
            ej.Status.NO_OVERLAP,
        ),
        "nan init": (template, image, {"init": np.full((3, 3), np.nan)}, ej.Status.NONFINITE),
    }
    for label, (t, i, kw, expected) in cases.items():
        kw = {"init": OFFSET, **kw}
        res = ej.align(t, i, **kw)
        assert res.status == expected, (label, ej.Status.describe(res.status))
        assert not bool(res.converged)
        assert np.isfinite(np.asarray(res.warp)).all(), label


def test_one_bad_pair_in_a_batch_costs_one_status():
    template, image, _ = make_pair()
    templates = np.stack([template, np.full_like(template, 3.0), template])
    images = np.stack([image, image, image * np.nan])
    res = ej.align_batch(templates, images, init=OFFSET, max_iters=30)
    single = ej.align(template, image, init=OFFSET, max_iters=30)
    np.testing.assert_array_equal(
        res.status, [ej.Status.CONVERGED, ej.Status.DEGENERATE, ej.Status.NONFINITE]
    )
    np.testing.assert_allclose(res.warp[0], single.warp, atol=1e-12)
    assert int(res.iterations[0]) == int(single.iterations)


def test_vmap_over_sixteen_pairs_equals_a_loop():
    rng = np.random.default_rng(3)
    image = real_image("camera", 128)
    warps = [
        OFFSET
        @ MOTIONS["affine"].matrix(
            jnp.asarray([1, 0, 0, 0, 1, 0] + 0.02 * rng.standard_normal(6) * [1, 1, 40, 1, 1, 40])
        )
        for _ in range(16)
    ]
    templates = jnp.stack([ej.warp_image(image, W, (48, 48)) for W in warps])
    images = jnp.broadcast_to(jnp.asarray(image), (16, 128, 128))
    run = partial(ej.align, motion="affine", init=OFFSET, max_iters=25)
    batched = jax.jit(jax.vmap(run))(templates, images)
    for k in range(16):
        single = run(templates[k], images[k])
        np.testing.assert_allclose(batched.warp[k], single.warp, atol=1e-10)
        assert int(batched.iterations[k]) == int(single.iterations)
        assert int(batched.status[k]) == int(single.status)
    assert len(set(np.asarray(batched.iterations).tolist())) > 1  # pairs stop on their own


# ------------------------------------------------------------------------ masks, colour, options
def test_template_mask_excludes_an_occluder():
    template, image, W = make_pair("affine", name="astronaut")
    occluded = template.copy()
    occluded[10:35, 5:30] = np.random.default_rng(0).uniform(0, 255, (25, 25))
    mask = np.ones_like(template, bool)
    mask[10:35, 5:30] = False
    masked = ej.align(occluded, image, init=OFFSET, template_mask=mask, max_iters=60)
    unmasked = ej.align(occluded, image, init=OFFSET, max_iters=60)
    assert masked.converged and corner_error(masked.warp, W) < 0.02
    assert corner_error(unmasked.warp, W) > 5 * corner_error(masked.warp, W)


def test_image_mask_excludes_invalid_image_pixels():
    template, image, W = make_pair("affine", name="camera")
    corrupted = image.copy()
    corrupted[50:70, 40:80] = np.nan  # missing data
    mask = np.isfinite(corrupted)
    res = ej.align(template, corrupted, init=OFFSET, image_mask=mask, max_iters=60)
    assert res.converged and corner_error(res.warp, W) < 0.05
    for method in ("ic-ecc",):
        res = ej.align(
            template, corrupted, init=OFFSET, image_mask=mask, method=method, max_iters=60
        )
        assert res.converged and corner_error(res.warp, W) < 0.05


def test_colour_alignment():
    from skimage import data

    image = data.astronaut()[100:228, 150:278].astype(np.float64)
    W = true_warp("affine")
    template = np.asarray(ej.warp_image(image, W, (64, 64))) * [0.9, 1.1, 1.0] + [5, -3, 0]
    res = ej.align(template, image, init=OFFSET, max_iters=60)
    assert res.converged and corner_error(res.warp, W) < 0.02
    np.testing.assert_allclose(res.rho, ej.ecc(template, image, res.warp), rtol=1e-10)
    ic = ej.align(template, image, init=OFFSET, max_iters=60, method="ic-ecc")
    assert ic.converged and corner_error(ic.warp, W) < 0.02


def test_blur_and_cubic_options():
    template, image, W = make_pair("affine", noise=3.0)
    blurred = ej.align(template, image, init=OFFSET, blur_sigma=1.0, max_iters=60)
    smooth = np.asarray(ej.warp_image(image, W, (64, 64), interpolation="cubic"))
    cubic = ej.align(smooth, image, init=OFFSET, interpolation="cubic", max_iters=60)
    assert blurred.converged and corner_error(blurred.warp, W) < 0.05
    assert cubic.converged and corner_error(cubic.warp, W) < 1e-3


def test_prefilter_is_less_biased_than_opencvs():
    """Border pixels of a blurred template are left out, so blurring costs little accuracy."""
    cv2 = pytest.importorskip("cv2")
    template, image, W = make_pair("affine", noise=3.0)
    sigma = 0.3 * ((5 - 1) * 0.5 - 1) + 0.8  # OpenCV's sigma for its 5x5 Gaussian
    ours = ej.align(template, image, init=OFFSET, blur_sigma=sigma, max_iters=60)
    init = OFFSET[:2].astype(np.float32)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 60, -1)
    _, theirs = cv2.findTransformECC(
        template.astype(np.float32),
        image.astype(np.float32),
        init,
        cv2.MOTION_AFFINE,
        criteria,
        None,
        5,
    )
    theirs = np.vstack([theirs, [0, 0, 1]])
    assert corner_error(ours.warp, W) < 0.5 * corner_error(theirs, W)


def test_pyramid_levels_carry_the_warp():
    template, image, W = make_pair("affine")
    res = ej.align(template, image, init=OFFSET, levels=2, max_iters=(10, 40))
    assert res.converged and corner_error(res.warp, W) < 0.02


def test_integer_images_align_like_floats():
    template, image, W = make_pair("affine")
    t8, i8 = np.clip(template, 0, 255).round().astype(np.uint8), image.round().astype(np.uint8)
    res8 = ej.align(t8, i8, init=OFFSET)
    res32 = ej.align(t8.astype(np.float32), i8.astype(np.float32), init=OFFSET)
    res16 = ej.align(t8.astype(np.uint16) * 200, i8.astype(np.uint16) * 200, init=OFFSET)
    assert res8.warp.dtype == jnp.float32
    np.testing.assert_array_equal(res8.warp, res32.warp)
    assert res16.converged and corner_error(res16.warp, res32.warp) < 1e-3


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"motion": "rigid"}, ValueError, "motion must be one of"),
        (
            {"method": "newton"},
            ValueError,
            r"method must be one of \['fa-ecc', 'fa-lk', 'ic-ecc', 'optimistix', 'sic'\]",
        ),
        ({"max_iters": -1}, ValueError, "max_iters must be an integer >= 0"),
        ({"max_iters": 2.5}, ValueError, "max_iters must be an integer >= 0"),
        ({"levels": 0}, ValueError, "levels must be an integer >= 1"),
        ({"levels": 2, "max_iters": (1, 2, 3)}, ValueError, "one per level"),
        ({"levels": 6}, ValueError, "levels=6 is too many for a 64x64 template"),
        ({"init": np.eye(2)}, ValueError, "init must be a 3x3 or 2x3 matrix"),
        ({"init": "random"}, ValueError, "init must be None, 'search' or a 3x3"),
        (
            {"template_mask": np.ones((5, 5))},
            ValueError,
            r"template_mask must have shape \(64, 64\)",
        ),
        ({"image_mask": np.ones((64, 64))}, ValueError, r"image_mask must have shape \(128, 128\)"),
        ({"interpolation": "nearest"}, ValueError, "interpolation must be one of"),
        ({"tol": -1.0}, ValueError, "tol must be a non-negative number"),
        ({"blur_sigma": "big"}, TypeError, "blur_sigma must be a non-negative number"),
        ({"adjoint": "magic"}, ValueError, "adjoint must be one of"),
        ({"solver": object()}, ValueError, "solver is only used with method='optimistix'"),
    ],
)
def test_bad_options_raise_naming_the_argument(kwargs, error, match):
    template, image, _ = make_pair()
    with pytest.raises(error, match=match):
        ej.align(template, image, **kwargs)


def test_bad_images_raise_naming_the_argument():
    template, image, _ = make_pair()
    with pytest.raises(ValueError, match="template must have shape"):
        ej.align(template.ravel(), image)
    with pytest.raises(TypeError, match="image must be real-valued"):
        ej.align(template, image.astype(complex))
    with pytest.raises(ValueError, match="same number of channels"):
        ej.align(np.stack([template] * 3, -1), image)
    with pytest.raises(ValueError, match="same batch size"):
        ej.align_batch(np.stack([template] * 2), np.stack([image] * 3))


def test_align_under_jit_with_traced_tolerance():
    template, image, _ = make_pair()
    run = jax.jit(lambda t, i, tol: ej.align(t, i, init=OFFSET, tol=tol, max_iters=40))
    loose, tight = run(template, image, 1e-1), run(template, image, 1e-8)
    assert int(loose.iterations) < int(tight.iterations)


def test_ecc_is_differentiable_in_images_and_warp():
    template, image, W = make_pair("affine", noise=1.0)
    # A generic warp: no template pixel lands exactly on a kink of the bilinear interpolant.
    W = jnp.asarray(W) + jnp.asarray(
        [[1.3e-4, -2.1e-4, 0.3137], [0.7e-4, 1.9e-4, -0.2719], [0, 0, 0]]
    )
    scale = np.array([[1e-3, 1e-3, 1], [1e-3, 1e-3, 1], [0, 0, 0]])
    direction = jnp.asarray(np.random.default_rng(0).standard_normal((3, 3)) * scale)
    g_warp = jax.grad(lambda w: ej.ecc(template, image, w))(W)
    fd = (
        ej.ecc(template, image, W + 1e-6 * direction)
        - ej.ecc(template, image, W - 1e-6 * direction)
    ) / 2e-6
    np.testing.assert_allclose(jnp.sum(g_warp * direction), fd, rtol=1e-5)
    t_dir = jnp.asarray(np.random.default_rng(1).standard_normal(template.shape))
    g_t = jax.grad(lambda t: ej.ecc(t, image, W))(jnp.asarray(template))
    fd_t = (
        ej.ecc(template + 1e-4 * t_dir, image, W) - ej.ecc(template - 1e-4 * t_dir, image, W)
    ) / 2e-4
    np.testing.assert_allclose(jnp.sum(g_t * t_dir), fd_t, rtol=1e-5)
    g_i = jax.grad(lambda i: ej.ecc(template, i, W))(jnp.asarray(image))
    assert np.isfinite(np.asarray(g_i)).all() and float(jnp.abs(g_i).sum()) > 0


def test_align_batch_strategies_agree():
    template, image, _ = make_pair()
    shifts = [[[0, 0, 0.4 * k], [0, 0, -0.3 * k], [0, 0, 0]] for k in range(4)]
    inits = jnp.asarray(OFFSET + np.asarray(shifts))
    templates, images = np.stack([template] * 4), np.stack([image] * 4)
    results = [
        ej.align_batch(templates, images, init=inits, max_iters=20, batch_size=size)
        for size in (1, 2, 4)
    ]
    for res in results[1:]:
        np.testing.assert_allclose(res.warp, results[0].warp, atol=1e-12)
        np.testing.assert_array_equal(res.iterations, results[0].iterations)
