"""The defaults, judged against OpenCV's defaults on two protocols (no option but ``motion``,
``init`` and the masks the test fixes).

(a) OpenCV's own ECC accuracy tests (``tests/opencv_protocol.py``): on ``skimage.data``
images, cases of each motion and of each Mask-test variant, ecc_jax must pass every case
OpenCV passes with its defaults, and more in total; and ``ej.ecc`` passes test_ecc.cpp's two
``computeECC`` cases.

(b) The paper's protocol (Sec. IV: a 100x100 target in ``camera``, sigma_i = 8, affine, the
start at the target's position; ``ej.experiments.make_pairs``): at every sigma_p the share
of pairs ending within 1 px^2 (eq. 27) is at least ``cv2.findTransformECC``'s with its
defaults (50 iterations, stop at |delta rho| < 0.001, gaussFiltSize 5), and at sigma_p = 2
the MSD over the pairs both converge is within 0.5 dB of that of the paper's exact algorithm
(``levels=1, blur_sigma=0``).

Both run in float32, as a user's images arrive, at two sizes: ``quick`` (the default run:
five images x 3 cases per variant, 16 pairs per sigma_p) and ``full`` (marked slow: five
images x 10 cases per variant, 50 pairs per sigma_p). The quick run keeps the claims'
teeth: OpenCV passes some cases of every variant and fails cases ecc_jax passes (13 more
passed of 105), and its PoC falls below ecc_jax's at sigma_p = 10 and 14.
"""

import cv2
import numpy as np
import pytest
from opencv_protocol import (
    MAX_RMS,
    SIGMAS_P,
    T_MSD,
    VARIANTS,
    cases,
    ecc_jax_paper_errors,
    ecc_jax_rms,
    opencv_paper_errors,
    opencv_rms,
    paper_pairs,
)

import ecc_jax as ej

IMAGES = ("camera", "astronaut", "coins", "moon", "coffee")
# (cases per image and variant of (a), pairs per sigma_p of (b)). The quick run's 15 cases
# of a variant are one vmap (align_batch's CPU chunk is 16): it compiles one program per
# variant, half the full run's (lax.map over chunks of 16 and a remainder); compiling is
# most of the time. The quick cases are the first of the full run's.
SCALES = {"quick": (3, 16), "full": (10, 50)}
FLOOR_DB = 0.5


@pytest.fixture(scope="module", params=["quick", pytest.param("full", marks=pytest.mark.slow)])
def scale(request):
    return SCALES[request.param]


# ----------------------------------------------------------------------------- (a)
@pytest.fixture(scope="module")
def protocol_results(scale):
    """{(image, variant): (opencv_rms, ecc_jax_rms)}, each (n,).

    The cases of one variant share shapes and masks, so each variant is one batch.
    """
    n = scale[0]
    results = {}
    for j, variant in enumerate(VARIANTS):
        by_image = {name: cases(name, variant, n, 100 * i + j) for i, name in enumerate(IMAGES)}
        ej_rms = ecc_jax_rms([c for case_list in by_image.values() for c in case_list], variant)
        for k, (name, case_list) in enumerate(by_image.items()):
            cv_rms = np.array([opencv_rms(c, variant) for c in case_list])
            results[name, variant] = cv_rms, ej_rms[k * n : (k + 1) * n]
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
    total = sum(len(cv) for cv, _ in protocol_results.values())
    assert ej_passed > cv_passed, f"ecc_jax {ej_passed} vs OpenCV {cv_passed} of {total}"
    # What was measured when the defaults were chosen (benchmarks/RESULTS.md): keep the margin.
    assert ej_passed >= 0.85 * total


def test_every_variant_is_exercised(protocol_results):
    # The protocol has teeth: OpenCV passes some cases of every variant and fails some overall.
    for variant in VARIANTS:
        assert any(
            (cv <= MAX_RMS).any() for (_, v), (cv, _) in protocol_results.items() if v == variant
        ), variant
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
def paper_errors(scale):
    """{sigma_p: (opencv, ecc_jax defaults, levels=1 blur_sigma=0)} eq. (27) errors, (n,)."""
    n = scale[1]
    out = {}
    for sigma_p in SIGMAS_P:
        pairs = paper_pairs(sigma_p, n)
        paper = ecc_jax_paper_errors(pairs, levels=1, blur_sigma=0.0) if sigma_p == 2.0 else None
        out[sigma_p] = opencv_paper_errors(pairs), ecc_jax_paper_errors(pairs), paper
    return out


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
