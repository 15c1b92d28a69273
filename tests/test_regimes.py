"""The imaging regimes (tests/regimes.py): FA-ECC's failure on interpolated pixel-scale detail,
the finest level's prefilter chosen from the data, and a fast subset of bench_regimes.py."""

import jax
import numpy as np
import pytest
import regimes
from opencv_protocol import paper_errors, paper_pairs

import ecc_jax as ej
from ecc_jax.methods import Config, FaEcc
from ecc_jax.objective import build_problem
from ecc_jax.prefilter import (
    DETAIL_LIMIT,
    FINE_BLUR_SIGMA,
    agreement,
    refines,
    template_detail,
)


def calcium_pairs(n: int, motion: str = "translation", seed: int = 0) -> list[regimes.Case]:
    return regimes.cases("calcium", motion, "small", n, seed)


def test_fa_ecc_walks_off_interpolated_pixel_scale_texture_unless_prefiltered():
    """The cause (ecc_jax.prefilter): started at the truth, unprefiltered FA-ECC oscillates
    away from rho's maximum; a 1 px prefilter (what "auto" picks here) stays."""
    cases = calcium_pairs(6)
    templates = np.stack([c.template for c in cases])
    images = np.stack([c.image for c in cases])
    truth = np.stack([c.warp for c in cases])
    common = {"motion": "translation", "init": truth, "levels": 1}
    paper = ej.align_batch(templates, images, blur_sigma=0.0, **common)
    auto = ej.align_batch(templates, images, **common)
    error_paper = regimes.corner_errors(np.asarray(paper.warp), cases)
    error_auto = regimes.corner_errors(np.asarray(auto.warp), cases)
    rho_at_truth = np.array([float(ej.ecc(c.template, c.image, c.warp)) for c in cases])
    walked = (error_paper > 0.1) & (np.asarray(paper.rho) < rho_at_truth)
    assert walked.sum() >= 3, error_paper  # it ends below the rho it started from
    assert np.all(np.asarray(auto.blur_sigma) == FINE_BLUR_SIGMA)
    assert np.all(np.asarray(auto.converged)) and np.median(error_auto) < 0.05, error_auto


def _problems(template, image, dtype=np.float64):
    t, i = (np.asarray(x, dtype)[..., None] for x in (template, image))
    return [
        build_problem(
            t,
            i,
            None,
            None,
            blur_sigma=b,
            interpolation="linear",
            image_gradients_needed=True,
            template_gradients_needed=False,
        )
        for b in (0.0, FINE_BLUR_SIGMA)
    ]


def test_agreement_tells_a_resampled_copy_from_interpolated_views():
    motion = ej.get_motion("affine")
    config = Config(motion, FaEcc(), (1,), ((0.0,),), "linear", False, "implicit")
    # the paper's protocol: the template is resampled from the image itself, plus noise
    pairs = paper_pairs(2.0, 8)
    templates, images = np.asarray(pairs.templates), np.asarray(pairs.images)
    found = [
        agreement(*_problems(t, i), config, motion.params(np.asarray(w, np.float64)))
        for t, i, w in zip(templates, images, pairs.warps, strict=True)
    ]
    assert sum(bool(refines(f)) for f in found) >= 6, [float(f.score) for f in found]
    # a noise-free resampled copy: the sharp images fit exactly, better than the blurred
    image = pairs.images[0].astype(np.float64)
    copy = np.asarray(ej.warp_image(image, pairs.warps[0], pairs.templates[0].shape))
    exact = agreement(*_problems(copy, image), config, motion.params(pairs.warps[0]))
    assert exact.sharp_residual < exact.blurred_residual and bool(refines(exact))
    # two interpolated views of a static pixel-scale texture: detail at the pixel scale
    case = calcium_pairs(1, "affine")[0]
    views = agreement(*_problems(case.template, case.image), config, motion.params(case.warp))
    assert views.detail > DETAIL_LIMIT and not bool(refines(views))


def _template_detail(template, mask=None) -> float:
    t = np.asarray(template, np.float64)[..., None]
    return float(template_detail(t, mask, FINE_BLUR_SIGMA, 0.0))


def test_the_template_detail_tells_pixel_scale_texture_from_a_photograph():
    photo = regimes.cases("natural", "translation", "small", 1, seed=0)[0].template
    texture = calcium_pairs(1)[0].template
    assert _template_detail(photo) < DETAIL_LIMIT < _template_detail(texture)
    # pixels outside the mask do not count, nor do their neighbours within the stencils
    mask = np.ones(photo.shape, bool)
    mask[:, : photo.shape[1] // 2] = False
    garbage = photo.copy()
    garbage[~mask] = np.random.default_rng(0).normal(0, 1e3, int((~mask).sum()))
    assert _template_detail(garbage, mask) == _template_detail(photo, mask)
    assert _template_detail(np.zeros((32, 32))) == np.inf  # a flat template: not defined


def _cond_count(template, images) -> int:
    """The conditionals left in the program of ``align_batch`` (a batched predicate
    becomes a select under vmap; an unbatched one stays a branch)."""
    jaxpr = jax.make_jaxpr(lambda x: ej.align_batch(template, x, motion="translation"))(images)
    return str(jaxpr).count(" cond[")


def test_a_shared_template_with_pixel_scale_detail_skips_the_sharp_stage_for_the_batch():
    cases = calcium_pairs(3)
    template, images = cases[0].template, np.stack([c.image for c in cases])
    assert _template_detail(template) > DETAIL_LIMIT
    auto = ej.align_batch(template, images, motion="translation")
    blurred = ej.align_batch(template, images, motion="translation", blur_sigma=FINE_BLUR_SIGMA)
    for field in ("warp", "rho", "iterations", "status"):
        np.testing.assert_array_equal(getattr(auto, field), getattr(blurred, field))
    assert np.all(np.asarray(auto.blur_sigma) == FINE_BLUR_SIGMA)
    # one branch for the whole batch: the shared template's test stays a conditional
    templates = np.broadcast_to(template, images.shape)
    assert _cond_count(template, images) == _cond_count(templates, images) + 1


def test_the_defaults_keep_the_paper_protocol_unprefiltered():
    pairs = paper_pairs(2.0, 16)
    res = ej.align_batch(pairs.templates, pairs.images, init=pairs.init)
    paper = ej.align_batch(pairs.templates, pairs.images, init=pairs.init, levels=1, blur_sigma=0)
    assert np.mean(np.asarray(res.blur_sigma) == 0) >= 0.8
    mean_error = np.mean(paper_errors(pairs, np.asarray(res.warp)))
    assert mean_error <= 1.1 * np.mean(paper_errors(pairs, np.asarray(paper.warp)))


@pytest.mark.parametrize(("motion", "draw"), [("translation", "small"), ("affine", "opencv")])
def test_no_class_loses_a_case_to_opencv(motion, draw):
    """A fast subset of bench_regimes.py: two cases per class, all classes in one batch."""
    cases = [
        case
        for i, regime in enumerate(regimes.CLASSES)
        for case in regimes.cases(regime, motion, draw, 2, seed=100 + i)
    ]
    cv_ok = regimes.passes(regimes.opencv_warps(cases), cases)
    warps, status, _ = regimes.ecc_jax_warps(cases)
    ok = regimes.passes(warps, cases)
    lost = [(c.regime, k) for k, c in enumerate(cases) if cv_ok[k] and not ok[k]]
    assert not lost and ok.sum() >= cv_ok.sum()
    assert np.all(status[regimes.corner_errors(warps, cases) > 1.0] > ej.Status.MAX_ITERS)
