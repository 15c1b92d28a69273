"""The five methods on the same machinery: recovery of known warps of every motion model
under a strong gain and bias, masks and colour, statuses in a vmapped batch, and the
optimistix method against FA-ECC and with other solvers.

(Each closed-form step against a direct numpy implementation: test_closed_form.py; every
method on the pyramid: test_pyramid.py; gradients of every method: test_gradients.py.)
"""

import numpy as np
import optimistix as optx
import pytest
from helpers import OFFSET, SHAPE, latin_square, make_pair, slow_except, true_warp
from skimage import data

import ecc_jax as ej
from ecc_jax.warps import MOTIONS

METHODS = sorted(ej.METHODS)


@pytest.mark.parametrize(("motion", "method"), latin_square(sorted(MOTIONS), METHODS))
def test_every_method_recovers_every_motion_under_a_strong_gain_and_bias(method, motion):
    # rho is invariant to gain and bias: the maximum stays at the true warp, rho = 1 there.
    template, image, W = make_pair(motion, gain=1.8, bias=-60.0)
    res = ej.align(template, image, motion=motion, method=method, init=OFFSET, max_iters=60)
    assert res.status == ej.Status.CONVERGED, ej.Status.describe(res.status)
    assert bool(res.converged)
    assert ej.corner_error(res.warp, W, SHAPE) < 0.02
    assert float(res.rho) > 0.9999
    np.testing.assert_allclose(res.warp, MOTIONS[motion].matrix(res.params))


@pytest.mark.parametrize("method", slow_except(set(METHODS) - {"optimistix"}, METHODS))
def test_every_method_with_masks_and_colour(method):
    image = data.astronaut()[100:228, 150:278].astype(np.float64)
    W = true_warp("affine")
    template = np.asarray(ej.warp_image(image, W, (64, 64))) * [0.9, 1.1, 1.0] + [5, -3, 0]
    template[10:30, 5:25] = np.random.default_rng(0).uniform(0, 255, (20, 20, 3))  # occluder
    template_mask = np.ones((64, 64), bool)
    template_mask[10:30, 5:25] = False
    image = image.copy()
    image[90:110, 60:100] = np.nan  # missing data, under the template's far corner
    res = ej.align(
        template,
        image,
        method=method,
        init=OFFSET,
        template_mask=template_mask,
        image_mask=np.isfinite(image).all(axis=2),
        max_iters=60,
    )
    assert res.converged, ej.Status.describe(res.status)
    assert ej.corner_error(res.warp, W, SHAPE) < 0.05


@pytest.mark.parametrize("method", slow_except(set(METHODS) - {"optimistix"}, METHODS))
def test_every_method_reports_trouble_per_pair_in_a_vmapped_batch(method):
    template, image, _ = make_pair()
    nan_image = image.copy()
    nan_image[40:60, 40:60] = np.nan
    templates = np.stack([template, np.full_like(template, 3.0), template, template])
    images = np.stack([image, image, nan_image, image])
    inits = np.stack([OFFSET, OFFSET, OFFSET, OFFSET + [[0, 0, 500], [0, 0, 0], [0, 0, 0]]])
    options = dict(method=method, max_iters=60)  # the compiled single run of the recovery test
    res = ej.align_batch(templates, images, init=inits, batch_size=4, **options)
    np.testing.assert_array_equal(
        res.status,
        [ej.Status.CONVERGED, ej.Status.DEGENERATE, ej.Status.NONFINITE, ej.Status.NO_OVERLAP],
    )
    assert np.isfinite(np.asarray(res.warp)).all()
    single = ej.align(template, image, init=OFFSET, **options)
    np.testing.assert_allclose(res.warp[0], single.warp, atol=1e-12)
    assert int(res.iterations[0]) == int(single.iterations)


# ----------------------------------------------------------------------------- optimistix
@pytest.mark.parametrize(
    ("name", "motion"),
    slow_except(
        {("camera", "affine"), ("astronaut", "affine")},
        [("camera", "affine"), ("coins", "homography"), ("astronaut", "affine")],
    ),
)
def test_optimistix_agrees_with_fa_ecc(name, motion):
    template, image, _ = make_pair(motion, name=name, gain=1.2, bias=9.0, noise=2.0)
    common = dict(motion=motion, init=OFFSET, max_iters=60, blur_sigma=0.0)  # one criterion
    ecc = ej.align(template, image, **common)
    lsq = ej.align(template, image, method="optimistix", **common)
    assert ecc.converged and lsq.converged
    assert ej.corner_error(lsq.warp, ecc.warp, SHAPE) < 0.02
    assert float(lsq.rho) >= float(ecc.rho) - 1e-6  # both at the maximum of rho


@pytest.mark.parametrize(
    "solver",
    [
        pytest.param(optx.GaussNewton(rtol=0.0, atol=0.0), id="GaussNewton"),
        # Each solver compiles its own program: the other families run with --runslow.
        pytest.param(optx.Dogleg(rtol=0.0, atol=0.0), id="Dogleg", marks=pytest.mark.slow),
        pytest.param(
            optx.IndirectLevenbergMarquardt(rtol=0.0, atol=0.0),
            id="IndirectLevenbergMarquardt",
            marks=pytest.mark.slow,
        ),
    ],
)
def test_optimistix_takes_any_solver(solver):
    template, image, W = make_pair("affine")
    res = ej.align(template, image, method="optimistix", solver=solver, init=OFFSET, max_iters=80)
    assert res.converged, ej.Status.describe(res.status)
    assert ej.corner_error(res.warp, W, SHAPE) < 0.02


def test_optimistix_solvers_own_criterion_stops_the_loop():
    template, image, W = make_pair("affine")
    solver = optx.LevenbergMarquardt(rtol=1e-6, atol=1e-6)
    res = ej.align(
        template, image, method="optimistix", solver=solver, init=OFFSET, tol=0.0, max_iters=60
    )
    assert res.converged and int(res.iterations) < 60
    assert ej.corner_error(res.warp, W, SHAPE) < 0.02


def test_optimistix_history_starts_at_the_initial_warp():
    template, image, _ = make_pair("affine")
    res = ej.align(  # one stage (blur_sigma=0): the history is the returned stage's
        template,
        image,
        method="optimistix",
        init=OFFSET,
        max_iters=20,
        history=True,
        levels=1,
        blur_sigma=0.0,
    )
    np.testing.assert_allclose(res.warps[0], OFFSET)
    np.testing.assert_allclose(res.rhos[0], ej.ecc(template, image, OFFSET), rtol=1e-10)
    assert np.all(np.diff(np.asarray(res.rhos[: int(res.iterations) + 1])) > -1e-12)


def test_bad_solver_raises():
    template, image, _ = make_pair()
    with pytest.raises(TypeError, match="solver must be an optimistix"):
        ej.align(template, image, method="optimistix", solver=object())
    with pytest.raises(TypeError, match="least-squares solver"):
        ej.align(template, image, method="optimistix", solver=optx.BFGS(rtol=1e-6, atol=1e-6))
    with pytest.raises(ValueError, match="solver is only used with method='optimistix'"):
        ej.align(template, image, method="sic", solver=optx.GaussNewton(rtol=0, atol=0))
