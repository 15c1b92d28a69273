"""The level loop's stopping rule (ecc_jax/loop.py): ``tol``, and the cycle an iteration
falls into about a kink of bilinear sampling, driven by a method that plays back steps."""

from typing import ClassVar

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import make_pair

import ecc_jax as ej
from ecc_jax.loop import CYCLE_SPAN
from ecc_jax.methods import StepOutput
from ecc_jax.results import RUNNING

TOL = 1e-4


class PlayBack(ej.AbstractMethod):
    """A method whose k-th step is ``steps[k % len(steps)]``, whatever the images."""

    image_gradients: ClassVar[bool] = False
    template_gradients: ClassVar[bool] = False
    gram_step: ClassVar[bool] = False
    steps: np.ndarray  # (K, 2) translation steps (px)

    def init(self, problem, config, params0):
        return None, jnp.zeros((), jnp.int32)

    def step(self, problem, data, config, p, carry, active):
        dp = jnp.asarray(self.steps, p.dtype)[carry % len(self.steps)]
        rho = jnp.asarray(0.9, p.dtype)
        return StepOutput(p + dp, rho, jnp.linalg.norm(dp), jnp.int32(RUNNING), carry + 1)


def play(steps, tol=TOL, max_iters=30) -> ej.Alignment:
    image = np.random.default_rng(0).random((40, 40), np.float32)
    method = PlayBack(np.asarray(steps, np.float64))
    return ej.align(
        image, image, motion="translation", method=method, levels=1, blur_sigma=0,
        max_iters=max_iters, tol=tol,
    )  # fmt: skip


# A period-3 cycle and a period-2 one, each step 5 tol long: the iterate comes back.
CYCLE_3 = 5 * TOL * np.array([[1.0, 0.0], [-0.5, 0.8], [-0.5, -0.8]])
CYCLE_2 = 5 * TOL * np.array([[0.6, 0.8], [-0.6, -0.8]])


@pytest.mark.parametrize("steps", [CYCLE_3, CYCLE_2], ids=["period 3", "period 2"])
def test_a_tight_cycle_stops_converged_once_it_closes(steps):
    res = play(steps)
    # After four updates (the window's steps all measured), the iterate is back where it
    # was len(steps) updates before.
    assert ej.Status.describe(res.status) == "CONVERGED" and int(res.iterations) == 4


def test_a_wide_cycle_is_no_convergence():
    res = play(CYCLE_3 * 1.01 * CYCLE_SPAN / 5)  # each step just above CYCLE_SPAN * tol
    assert ej.Status.describe(res.status) == "MAX_ITERS" and int(res.iterations) == 30


def test_tol_zero_runs_every_iteration_even_in_a_cycle():
    res = play(CYCLE_2, tol=0.0)
    assert ej.Status.describe(res.status) == "MAX_ITERS" and int(res.iterations) == 30


def test_steps_that_keep_their_direction_stop_only_below_tol():
    steps = 3 * TOL * 0.7 ** np.arange(30)[:, None] * np.array([[0.6, 0.8]])
    res = play(steps)
    first_below = int(np.argmax(np.linalg.norm(steps, axis=1) < TOL))
    assert ej.Status.describe(res.status) == "CONVERGED"
    assert int(res.iterations) == first_below + 1


def test_the_step_that_meets_tol_is_measured_not_applied():
    # A stopped pair returns the warp its last step started from, with the rho that
    # step's pass measured there (no pass of its own); a MAX_ITERS pair takes one.
    steps = 3 * TOL * 0.5 ** np.arange(30)[:, None] * np.array([[0.6, 0.8]])
    res = play(steps)
    last = int(res.iterations)  # the step below tol, counted, not applied
    np.testing.assert_allclose(res.params, steps[: last - 1].sum(axis=0), rtol=1e-6)
    assert float(res.rho) == pytest.approx(0.9)  # PlayBack's measured rho

    template, image, W = make_pair("euclidean")
    start = W + np.array([[0, 0, 0.5], [0, 0, -0.3], [0, 0, 0]])  # px off the truth
    options = dict(motion="euclidean", levels=1, blur_sigma=0.0)
    for max_iters, status in [(50, "CONVERGED"), (2, "MAX_ITERS")]:
        res = ej.align(template, image, init=start, max_iters=max_iters, history=True, **options)
        assert ej.Status.describe(res.status) == status
        again = ej.align(template, image, init=res.warp, max_iters=0, **options)  # a pass
        assert float(res.rho) == pytest.approx(float(again.rho), abs=1e-12)
        warps, n = np.asarray(res.warps), int(res.iterations)
        assert np.array_equal(warps[n], warps[n - 1]) == (status == "CONVERGED")
