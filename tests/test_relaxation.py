"""Relaxed forward-additive steps (``relaxation``): the factor's rule on iterations whose
gain is known, the fixed point unchanged, fewer iterations where the steps overshoot, and
``"auto"``'s choice.

Padding rows of a chunk (a non-finite init) are checked here too: they count no pixel.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import regimes
from helpers import make_pair

import ecc_jax as ej
from ecc_jax.methods.ecc import MAX_CORRECTED_GAIN, Relaxation, relaxation_factor
from ecc_jax.synthetic import demo_pair


def linear_iteration(gain: float, steps: int, error0=(1.0, -0.6)):
    """The factors of ``relaxation_factor`` on steps ``dp = -gain e`` (the error ``e``
    updated by each applied step), and the errors after each."""
    e = jnp.asarray(error0, jnp.float64)
    carry = Relaxation.start(e)
    factors, errors = [], []
    for _ in range(steps):
        dp = -gain * e
        omega, carry = relaxation_factor(dp, carry)
        e = e + omega * dp
        factors.append(float(omega))
        errors.append(float(jnp.linalg.norm(e)))
    return np.array(factors), np.array(errors)


@pytest.mark.parametrize("gain", [1.4, 0.7])
def test_a_steady_gain_is_corrected_from_its_first_estimate_on(gain):
    factors, errors = linear_iteration(gain, 3)
    # The first plain step shows nothing; the second measures the ratio, is scaled by
    # 1 / gain and lands on the fixed point; the step after it (of what rounding left)
    # stays relaxed, the gain it measures agreeing.
    np.testing.assert_allclose(factors, [1, 1 / gain, 1 / gain], rtol=1e-12)
    assert errors[1] < 1e-12 < errors[0]


@pytest.mark.parametrize(
    "gain", [0.9, 1.1, 1.0 / MAX_CORRECTED_GAIN - 0.1, MAX_CORRECTED_GAIN + 0.1]
)
def test_fast_or_uncorrectable_gains_take_plain_steps(gain):
    # |1 - gain| <= RELAXATION_ONSET converges fast enough; gains outside
    # (1 / MAX_CORRECTED_GAIN, MAX_CORRECTED_GAIN) are not trusted.
    factors, _ = linear_iteration(gain, 6)
    np.testing.assert_array_equal(factors, np.ones(6))


def test_a_turn_of_the_path_ends_the_relaxation():
    carry = Relaxation.start(jnp.zeros(2))
    # q = -0.4 (gain 1.4): relaxed; then a step back (q = -1.05, gain 2.45) and one more
    # (gain 0.17) each disagree with the estimate before: plain steps.
    steps = [[1.0, 0.0], [-0.4, 0.0], [0.3, 0.0], [0.25, 0.0]]
    factors = []
    for dp in steps:
        omega, carry = relaxation_factor(jnp.asarray(dp), carry)
        factors.append(float(omega))
    assert factors[:2] == [1.0, pytest.approx(1 / 1.4)] and factors[2:] == [1.0, 1.0]


def test_no_gradient_flows_through_the_factor():
    carry = Relaxation.start(jnp.zeros(2))
    _, carry = relaxation_factor(jnp.asarray([1.0, -0.6]), carry)
    dp = jnp.asarray([-0.4, 0.24])
    grad = jax.grad(lambda d: relaxation_factor(d, carry)[0])(dp)
    assert float(relaxation_factor(dp, carry)[0]) == pytest.approx(1 / 1.4)
    np.testing.assert_array_equal(grad, 0)


def simdata_pairs(n: int, seed: int, side: int = 128):
    """Pairs as jnormcorre's ``SimData`` makes frames: the template a crop of the calcium
    scene (static pixel-scale texture), the image the scene shifted by up to 1.5 px
    (bilinear), noise on both. Returns the templates and images (n, side, side)."""
    rng = np.random.default_rng(seed)
    templates, images = [], []
    for _ in range(n):
        scene = regimes.calcium_field(rng).astype(np.float32)
        W = np.eye(3)
        W[:2, 2] = 40 + rng.uniform(-1.5, 1.5, 2)
        noise = rng.normal(0, 2, (2, side, side)).astype(np.float32)
        templates.append(scene[40 : 40 + side, 40 : 40 + side] + noise[0])
        images.append(np.asarray(ej.warp_image(scene, W, (side, side))) + noise[1])
    return np.stack(templates), np.stack(images)


@pytest.mark.parametrize("motion", ["translation", "euclidean"])
def test_relaxed_steps_reach_the_same_warps_in_fewer_iterations(motion):
    # On the static pixel-scale texture FA-ECC's steps overshoot steadily (6.3 and 6.8
    # iterations unrelaxed here, 4.0 and 4.5 relaxed).
    templates, images = simdata_pairs(6, seed=3)
    plain = ej.align_batch(templates, images, motion=motion, relaxation=False)
    relaxed = ej.align_batch(templates, images, motion=motion, relaxation=True)
    assert np.all(ej.Status.ok(np.asarray(plain.status)))
    assert np.all(ej.Status.ok(np.asarray(relaxed.status)))
    shape = templates.shape[1:]
    apart = [ej.corner_error(a, b, shape) for a, b in zip(plain.warp, relaxed.warp, strict=True)]
    assert max(apart) < 1e-3  # px: both stop within tol of one fixed point
    assert np.mean(relaxed.iterations) < 0.8 * np.mean(plain.iterations)


def test_auto_is_off_for_the_papers_algorithm_and_on_otherwise():
    template, image, _ = demo_pair()

    def iterations(**options):
        res = ej.align(template, image, motion="affine", **options)
        return np.asarray(res.warp), int(res.iterations)

    paper = {"levels": 1, "blur_sigma": 0.0}
    for auto, chosen in [(paper, {**paper, "relaxation": False}), ({}, {"relaxation": True})]:
        (auto_warp, auto_iterations), (warp, chosen_iterations) = (
            iterations(**auto),
            iterations(**chosen),
        )
        np.testing.assert_array_equal(auto_warp, warp)
        assert auto_iterations == chosen_iterations
    # (and the two differ: relaxation acts on this pair)
    assert iterations(relaxation=True)[1] != iterations(relaxation=False)[1]


@pytest.mark.parametrize("bad", ["yes", 1, None])
def test_a_bad_relaxation_names_the_argument(bad):
    template, image, _ = make_pair("translation")
    with pytest.raises(ValueError, match="relaxation"):
        ej.align(template, image, relaxation=bad)


def test_a_non_finite_init_row_counts_no_pixel():
    # A stack chunk's padding rows have a NaN init: NONFINITE, no iteration, and the other
    # rows as they are alone.
    template, image, W = make_pair("translation")
    images = np.stack([image, image])
    inits = np.stack([np.eye(3), np.full((3, 3), np.nan)])
    inits[0, :2, 2] = W[:2, 2].round()
    res = ej.align_batch(template, images, motion="translation", init=inits)
    alone = ej.align(template, image, motion="translation", init=inits[0])
    assert int(res.status[1]) == ej.Status.NONFINITE and int(res.iterations[1]) == 0
    np.testing.assert_allclose(res.warp[0], alone.warp, atol=1e-6)
    assert int(res.iterations[0]) == int(alone.iterations)
