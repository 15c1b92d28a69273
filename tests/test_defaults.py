"""The defaults, judged against OpenCV's defaults on two protocols (no option but ``motion``,
``init`` and the masks the test fixes).

(a) OpenCV's own ECC accuracy tests (``tests/opencv_protocol.py``): on five ``skimage.data``
images, 10 cases of each motion and of each Mask-test variant, ecc_jax must pass every case
OpenCV passes with its defaults, and more in total; and ``ej.ecc`` passes test_ecc.cpp's two
``computeECC`` cases.

(b) The paper's protocol (Sec. IV: a 100x100 target in ``camera``, sigma_i = 8, affine, the
start at the target's position; ``ej.experiments.make_pairs``): at every sigma_p the share
of pairs ending within 1 px^2 (eq. 27) is at least ``cv2.findTransformECC``'s with its
defaults (50 iterations, stop at |delta rho| < 0.001, gaussFiltSize 5), and at sigma_p = 2
the MSD over the pairs both converge is within 0.5 dB of that of the paper's exact algorithm
(``levels=1, blur_sigma=0``).

Both run in float32, as a user's images arrive.
"""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from opencv_protocol import MAX_RMS, VARIANTS, cases, motion_of, opencv_rms, warp_rms
from skimage import data

import ecc_jax as ej
from ecc_jax import experiments

IMAGES = ("camera", "astronaut", "coins", "moon", "coffee")
CASES = 10
SIGMAS_P = (2.0, 6.0, 10.0, 14.0)
PAIRS = 50
T_MSD = 1.0  # px^2
FLOOR_DB = 0.5
CV_DEFAULT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 0.001)


# ----------------------------------------------------------------------------- (a)
def ecc_jax_rms(case_list, variant: str) -> np.ndarray:
    """ecc_jax with its defaults on a list of cases of one variant: the warp RMS per case."""
    first = case_list[0]
    masks = {
        "image_mask": None if first.image_mask is None else first.image_mask > 0,
        "template_mask": None if first.template_mask is None else first.template_mask > 0,
    }
    motion = motion_of(variant)
    res = ej.align_batch(
        np.stack([c.template for c in case_list]),
        np.stack([c.image for c in case_list]),
        motion=motion,
        **{k: v for k, v in masks.items() if v is not None},
    )
    ok = np.asarray(res.status) <= ej.Status.MAX_ITERS
    warps = np.asarray(res.warp)
    rms = [warp_rms(w, c.warp, motion) for w, c in zip(warps, case_list, strict=True)]
    return np.where(ok, rms, np.inf)


@pytest.fixture(scope="module")
def protocol_results():
    """{(image, variant): (opencv_rms, ecc_jax_rms)}, each (CASES,).

    The cases of one variant share shapes and masks, so each variant is one batch.
    """
    results = {}
    for j, variant in enumerate(VARIANTS):
        by_image = {name: cases(name, variant, CASES, 100 * i + j) for i, name in enumerate(IMAGES)}
        ej_rms = ecc_jax_rms([c for case_list in by_image.values() for c in case_list], variant)
        for k, (name, case_list) in enumerate(by_image.items()):
            cv_rms = np.array([opencv_rms(c, variant) for c in case_list])
            results[name, variant] = cv_rms, ej_rms[k * CASES : (k + 1) * CASES]
    return results


def test_defaults_pass_every_case_opencv_passes(protocol_results):
    lost = [
        (name, variant, k)
        for (name, variant), (cv_rms, ej_rms) in protocol_results.items()
        for k in np.flatnonzero((cv_rms <= MAX_RMS) & ~(ej_rms <= MAX_RMS))
    ]
    assert not lost, f"cases OpenCV passes and ecc_jax's defaults fail: {lost}"


def test_defaults_pass_more_cases_than_opencv(protocol_results):
    cv_passed = sum(int((cv <= MAX_RMS).sum()) for cv, _ in protocol_results.values())
    ej_passed = sum(int((ej_ <= MAX_RMS).sum()) for _, ej_ in protocol_results.values())
    total = len(protocol_results) * CASES
    assert ej_passed > cv_passed, f"ecc_jax {ej_passed} vs OpenCV {cv_passed} of {total}"
    # What was measured when the defaults were chosen (benchmarks/RESULTS.md): keep the margin.
    assert ej_passed >= 0.85 * total


def test_every_variant_is_exercised(protocol_results):
    # The protocol has teeth: OpenCV passes some cases of every variant and fails some overall.
    for variant in VARIANTS:
        assert any((protocol_results[n, variant][0] <= MAX_RMS).any() for n in IMAGES), variant
    assert any((cv > MAX_RMS).any() for cv, _ in protocol_results.values())


def test_compute_ecc_cases_of_opencv():
    # Video_ECC_Test_Compute.accuracy: computeECC(warped, test, mask) = -0.5.
    test = np.array([[1, 0, 0]] * 3, np.float32)
    warped = np.array([[0, 1, 0]] * 3, np.float32)
    mask = np.ones((3, 3), bool)
    assert float(ej.ecc(warped, test, template_mask=mask)) == pytest.approx(-0.5, abs=1e-5)
    assert float(cv2.computeECC(warped, test, mask.astype(np.uint8))) == pytest.approx(-0.5, 1e-5)
    # bug_14657: an unsigned image against itself is 1 (its zero-mean values are signed).
    img = np.array([[10, 10], [10, 6]], np.uint8)
    assert float(ej.ecc(img, img)) == pytest.approx(1.0, abs=1e-5)


# ----------------------------------------------------------------------------- (b)
@pytest.fixture(scope="module")
def paper_errors():
    """{sigma_p: (opencv, ecc_jax defaults, levels=1 blur_sigma=0)} eq. (27) errors, (PAIRS,).

    One crop margin for every sigma_p (the widest one's), so every run has one shape.
    """
    camera = data.camera().astype(np.float32)
    margin = experiments.default_margin(max(SIGMAS_P))
    out = {}
    for sigma_p in SIGMAS_P:
        key = jax.random.PRNGKey(int(10 * sigma_p))
        pairs = experiments.make_pairs(key, camera, PAIRS, sigma_p, margin=margin)
        pairs = jax.tree.map(lambda x: x.astype(jnp.float32), pairs)
        paper = ecc_jax_errors(pairs, levels=1, blur_sigma=0.0) if sigma_p == 2.0 else None
        out[sigma_p] = opencv_errors(pairs), ecc_jax_errors(pairs), paper
    return out


def opencv_errors(pairs) -> np.ndarray:
    """eq. (27) errors of cv2.findTransformECC with its defaults (inf where it raises)."""
    init = np.asarray(pairs.init, np.float32)[:2]
    warps = []
    for t, i in zip(np.asarray(pairs.templates), np.asarray(pairs.images), strict=True):
        try:
            _, w = cv2.findTransformECC(t, i, init.copy(), cv2.MOTION_AFFINE, CV_DEFAULT_CRITERIA)
            warps.append(np.vstack([w, [0, 0, 1]]))
        except cv2.error:
            warps.append(np.full((3, 3), np.nan))
    return errors_of(pairs, np.array(warps, np.float32))


def ecc_jax_errors(pairs, **options) -> np.ndarray:
    res = ej.align_batch(pairs.templates, pairs.images, init=pairs.init, **options)
    ok = np.asarray(res.status) <= ej.Status.MAX_ITERS
    warps = np.where(ok[:, None, None], res.warp, np.nan)
    return errors_of(pairs, warps)


def errors_of(pairs, warps) -> np.ndarray:
    e = jax.vmap(experiments.point_errors, in_axes=(0, 0, None))(warps, pairs.warps, pairs.points)
    return np.nan_to_num(np.asarray(e, np.float64), nan=np.inf)


@pytest.mark.parametrize("sigma_p", SIGMAS_P)
def test_defaults_converge_at_least_as_often_as_opencv(paper_errors, sigma_p):
    opencv, ours, _ = paper_errors[sigma_p]
    poc, cv_poc = 100 * np.mean(ours <= T_MSD), 100 * np.mean(opencv <= T_MSD)
    assert poc >= cv_poc, f"sigma_p = {sigma_p}: PoC {poc}% vs OpenCV's {cv_poc}%"


def test_defaults_keep_the_papers_floor(paper_errors):
    _, default, paper = paper_errors[2.0]
    both = (default <= T_MSD) & (paper <= T_MSD)
    assert both.mean() > 0.9
    gap_db = 10 * np.log10(default[both].mean() / paper[both].mean())
    assert abs(gap_db) <= FLOOR_DB, f"MSD floor {gap_db:+.2f} dB from levels=1, blur_sigma=0"
