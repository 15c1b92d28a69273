"""ej.align end to end (the default method): recovery on real images, termination, history,
status, masks, colour, batches, dtypes and input errors.

(Every method on every motion model, and with masks, colour and failed pairs in a batch:
test_methods.py. Gradients, the adjoints included: test_gradients.py.)
"""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import real_image
from helpers import OFFSET, SHAPE, make_pair, true_warp

import ecc_jax as ej
from ecc_jax.loop import ran_away
from ecc_jax.objective import build_problem
from ecc_jax.warps import MOTIONS


@pytest.mark.parametrize("name", ["astronaut", "coins", "brick", "text"])
def test_recovers_affine_on_more_images_with_noise(name):
    template, image, W = make_pair("affine", name=name, gain=1.3, bias=-20.0, noise=2.0)
    res = ej.align(template, image, init=OFFSET, max_iters=60)
    assert res.converged
    assert ej.corner_error(res.warp, W, SHAPE) < 0.1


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
    res = ej.align(template, image, init=OFFSET, max_iters=20, history=True, levels=1, blur_sigma=0)
    n = int(res.iterations)
    assert res.warps.shape == (21, 3, 3) and res.rhos.shape == (21,)
    np.testing.assert_allclose(res.warps[0], OFFSET)
    np.testing.assert_allclose(res.warps[n:], jnp.broadcast_to(res.warp, (21 - n, 3, 3)))
    np.testing.assert_allclose(res.rhos[n:], res.rho)
    for j in (0, 1, n // 2):
        np.testing.assert_allclose(res.rhos[j], ej.ecc(template, image, res.warps[j]), rtol=1e-10)
    errors = np.asarray(ej.corner_error(res.warps[: n + 1], W, SHAPE))
    assert errors[-1] < 0.02 < errors[0]
    assert np.all(np.diff(np.asarray(res.rhos[: n + 1])) > -1e-9)  # rho rises (near optimum)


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
    assert masked.converged and ej.corner_error(masked.warp, W, SHAPE) < 0.02
    assert ej.corner_error(unmasked.warp, W, SHAPE) > 5 * ej.corner_error(masked.warp, W, SHAPE)


def test_image_mask_excludes_invalid_image_pixels():
    template, image, W = make_pair("affine", name="camera")
    corrupted = image.copy()
    corrupted[50:70, 40:80] = np.nan  # missing data
    mask = np.isfinite(corrupted)
    res = ej.align(template, corrupted, init=OFFSET, image_mask=mask, max_iters=60)
    assert res.converged and ej.corner_error(res.warp, W, SHAPE) < 0.05


def test_colour_alignment():
    from skimage import data

    image = data.astronaut()[100:228, 150:278].astype(np.float64)
    W = true_warp("affine")
    template = np.asarray(ej.warp_image(image, W, (64, 64))) * [0.9, 1.1, 1.0] + [5, -3, 0]
    res = ej.align(template, image, init=OFFSET, max_iters=60)
    assert res.converged and ej.corner_error(res.warp, W, SHAPE) < 0.02
    np.testing.assert_allclose(res.rho, ej.ecc(template, image, res.warp), rtol=1e-10)


OPENCV_5X5_SIGMA = 0.3 * ((5 - 1) * 0.5 - 1) + 0.8  # OpenCV's sigma for its 5x5 Gaussian


def test_blur_and_cubic_options():
    template, image, W = make_pair("affine", noise=3.0)
    # OpenCV's 5x5 prefilter's sigma, as in the next test: one compiled program for both.
    blurred = ej.align(template, image, init=OFFSET, blur_sigma=OPENCV_5X5_SIGMA, max_iters=60)
    smooth = np.asarray(ej.warp_image(image, W, (64, 64), interpolation="cubic"))
    cubic = ej.align(smooth, image, init=OFFSET, interpolation="cubic", max_iters=60)
    assert blurred.converged and ej.corner_error(blurred.warp, W, SHAPE) < 0.05
    assert cubic.converged and ej.corner_error(cubic.warp, W, SHAPE) < 1e-3


def test_prefilter_is_less_biased_than_opencvs():
    """Border pixels of a blurred template are left out, so blurring costs little accuracy."""
    cv2 = pytest.importorskip("cv2")
    template, image, W = make_pair("affine", noise=3.0)
    ours = ej.align(template, image, init=OFFSET, blur_sigma=OPENCV_5X5_SIGMA, max_iters=60)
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
    assert ej.corner_error(ours.warp, W, SHAPE) < 0.5 * ej.corner_error(theirs, W, SHAPE)


def test_pyramid_levels_carry_the_warp():
    template, image, W = make_pair("affine")
    res = ej.align(template, image, init=OFFSET, levels=2, max_iters=(10, 40))
    assert res.converged and ej.corner_error(res.warp, W, SHAPE) < 0.02


def test_integer_images_align_like_floats():
    template, image, W = make_pair("affine")
    t8, i8 = np.clip(template, 0, 255).round().astype(np.uint8), image.round().astype(np.uint8)
    res8 = ej.align(t8, i8, init=OFFSET)
    res32 = ej.align(t8.astype(np.float32), i8.astype(np.float32), init=OFFSET)
    res16 = ej.align(t8.astype(np.uint16) * 200, i8.astype(np.uint16) * 200, init=OFFSET)
    assert res8.warp.dtype == jnp.float32
    np.testing.assert_array_equal(res8.warp, res32.warp)
    assert res16.converged and ej.corner_error(res16.warp, res32.warp, SHAPE) < 1e-3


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
    for size in (1, 4):  # one template shared by the pairs: the same alignments
        shared = ej.align_batch(template, images, init=inits, max_iters=20, batch_size=size)
        np.testing.assert_allclose(shared.warp, results[0].warp, atol=1e-9)
        np.testing.assert_array_equal(shared.iterations, results[0].iterations)


def test_the_runaway_rule_flags_each_way_a_warp_runs_away():
    """loop.ran_away (status DIVERGED): centre off the image, a mirroring, area or stretch
    beyond 4x."""
    t = np.zeros((20, 20, 1))
    i = np.zeros((40, 40, 1))
    problem = build_problem(
        t,
        i,
        None,
        None,
        blur_sigma=0.0,
        interpolation="linear",
        image_gradients_needed=False,
        template_gradients_needed=False,
    )
    start = np.eye(3)

    def warp(a, b, c, d, tx=0.0, ty=0.0):
        return np.array([[a, b, tx], [c, d, ty], [0, 0, 1.0]])

    assert not bool(ran_away(problem, warp(1.1, 0.1, -0.1, 0.9, 5.0, 3.0), start))
    assert bool(ran_away(problem, warp(1, 0, 0, 1, 40.0), start))  # centre off the image
    assert bool(ran_away(problem, warp(2.1, 0, 0, 2.0), start))  # area x4.2
    assert not bool(ran_away(problem, warp(1.9, 0, 0, 2.0), start))  # area x3.8
    assert bool(ran_away(problem, warp(2.0, 0, 0, 0.45), start))  # stretch 4.4, area 0.9
    # relative to the start: the same stretched warp from a stretched start is plausible
    assert not bool(ran_away(problem, warp(2.0, 0, 0, 0.45), warp(2.0, 0, 0, 0.5)))
    # a mirroring (area factor -0.97, stretch 1.03: what a coarse level of the 'cells'
    # regime reached from the identity) runs away; the same from a mirrored start does not
    mirrored = warp(0.666, 1.071, 0.588, -0.514, -11.4, 12.7)
    assert bool(ran_away(problem, mirrored, start))
    assert not bool(ran_away(problem, mirrored, warp(0.7, 1.0, 0.6, -0.5)))
