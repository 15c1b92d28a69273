"""Migrating from OpenCV: every row of the README's "Migrating from OpenCV" table, tested.

Each test calls ``cv2.findTransformECC``, ``findTransformECCWithMask`` or
``findTransformECCMultiScale`` with the argument of its row and ``ej.align`` with the mapped
argument, on one real pair, and checks that both converge to the same warp: within
``TOLERANCE_PX`` = 0.05 px at the four template corners (``corner_distance``).

Protocol (that of ``tests/test_opencv_parity.py``, whose helpers it imports): a 64x64
template is cut by ``ej.warp_image`` from a 128x128 grey crop of a ``skimage.data`` image
with a known warp ``W_true = T @ S @ W`` (``W``: a random near-identity warp of the motion,
``random_warp``; ``S``: an optional extra translation; ``T``: the translation that centres
the template, ``offset()``), and both libraries start at ``T``. OpenCV gets float32 arrays,
ecc_jax the same values in float64 (``tests/conftest.py`` enables x64). Every ``ej.align``
call passes ``levels`` and ``blur_sigma`` explicitly (their defaults are "auto") and
``tol=0`` (``tol`` has no OpenCV equivalent); OpenCV gets ``gaussFiltSize=1`` (no blur)
except in the blur rows. "Converged" means: OpenCV did not raise, ecc_jax ended with
CONVERGED or MAX_ITERS, and, where the pair is exact (no blur, no 8-bit rounding), both lie
within ``TRUTH_PX`` of ``W_true``.

Where an argument changes the answer (the initial warp, the masks, ``nlevels``,
``itersPerLevel``) the test also shows that leaving it out, or mapping it wrongly, lands far
from the truth, so a wrong mapping fails the test. The blur rows cannot show that on
noise-free pairs (a prefilter barely moves the optimum there); ``blur_sigma``'s value is
pinned by ``test_gauss_filt_size_kernel`` instead, against OpenCV's kernels and blurred images.
"""

import math

import cv2
import numpy as np
import pytest
from conftest import real_image
from test_opencv_parity import CV_MOTION, TEMPLATE_SIZE, corner_distance, offset, random_warp

import ecc_jax as ej

IMAGE_SIZE = 128
SEED = 20080310
TOLERANCE_PX = 0.05  # OpenCV vs ecc_jax, at the template corners
TRUTH_PX = 0.05  # each library vs the true warp, on exact pairs
MISS_PX = 2 * TOLERANCE_PX  # a left-out or mis-mapped argument lands at least this far off
ITERATIONS = 50  # findTransformECC's default criteria.maxCount, and ej.align's max_iters
COUNT = (cv2.TERM_CRITERIA_COUNT, ITERATIONS, 0.0)
OK = (ej.Status.CONVERGED, ej.Status.MAX_ITERS)


# ----------------------------------------------------------------------------- helpers
def equivalent_blur_sigma(k: int) -> float:
    """The README's ``blur_sigma`` for OpenCV's ``gaussFiltSize = k`` (the table's formula)."""
    if k <= 1:
        return 0.0
    fixed = {3: math.sqrt(0.5), 5: 1.0, 7: math.sqrt(1.875)}  # OpenCV's fixed 3/5/7-tap kernels
    return fixed.get(k, 0.3 * ((k - 1) * 0.5 - 1) + 0.8)


def make_pair(name: str, motion: str, *, seed: int = 0, shift=(0.0, 0.0), eight_bit=False):
    """(template (64, 64), image (128, 128), W_true 3x3): float32 values held as float64.

    ``eight_bit`` rounds both images to integers, the values findTransformECCMultiScale
    converts its inputs to.
    """
    rng = np.random.default_rng([SEED, seed])
    image = real_image(name, IMAGE_SIZE)
    S = np.eye(3)
    S[:2, 2] = shift
    truth = offset() @ S @ random_warp(motion, rng)
    template = np.asarray(ej.warp_image(image, truth, (TEMPLATE_SIZE, TEMPLATE_SIZE)))
    rounding = np.rint if eight_bit else lambda a: a
    return (as_float32_values(rounding(template)), as_float32_values(rounding(image)), truth)


def as_float32_values(a) -> np.ndarray:
    return np.asarray(a, np.float32).astype(np.float64)


def f32(a) -> np.ndarray:
    return np.ascontiguousarray(a, np.float32)


def opencv_warp(motion: str, W) -> np.ndarray:
    """A 3x3 warp as OpenCV's warpMatrix: float32, 2x3 unless a homography."""
    return f32(W if motion == "homography" else W[:2])


def as_3x3(W) -> np.ndarray:
    W = np.asarray(W, np.float64)
    return np.vstack([W, [0.0, 0.0, 1.0]]) if W.shape == (2, 3) else W


def cv_find(template, image, motion="affine", *, criteria=COUNT, input_mask=None, gauss=1):
    """cv2.findTransformECC from ``offset()``: (rho, 3x3 warp). A cv2.error fails the test."""
    rho, W = cv2.findTransformECC(
        f32(template),
        f32(image),
        opencv_warp(motion, offset()),
        CV_MOTION[motion],
        criteria,
        input_mask,
        gauss,
    )
    return rho, as_3x3(W)


def cv_multiscale(template, image, *, nlevels: int, iters_per_level=None):
    """cv2.findTransformECCMultiScale (affine, COUNT, no blur, bilinear) from ``offset()``."""
    params = cv2.ECCParameters()
    params.motionType = cv2.MOTION_AFFINE
    params.criteria = COUNT
    params.nlevels = nlevels
    params.gaussFiltSize = 0  # findTransformECCMultiScale: 0 = no blur
    params.interpolation = cv2.INTER_LINEAR
    if iters_per_level is not None:
        params.itersPerLevel = iters_per_level
    _, W = cv2.findTransformECCMultiScale(
        f32(template), f32(image), opencv_warp("affine", offset()), params
    )
    return as_3x3(W)


def ej_align(template, image, **options) -> ej.Alignment:
    """ej.align from ``offset()``, with the mapped equivalent of OpenCV's call by default."""
    defaults = dict(
        motion="affine", init=offset(), max_iters=ITERATIONS, tol=0.0, levels=1, blur_sigma=0.0
    )
    return ej.align(template, image, **{**defaults, **options})


def assert_same_warp(row: str, cv_warp, res: ej.Alignment, truth=None) -> float:
    """Both converged (on an exact pair: to the truth) and agree within TOLERANCE_PX."""
    status = ej.Status.describe(res.status)
    warp = np.asarray(res.warp)
    gap = corner_distance(warp, cv_warp)
    line = (
        f"{row}: ecc_jax {status}, {int(res.iterations)} iterations; OpenCV vs ecc_jax {gap:.2e} px"
    )
    if truth is not None:
        cv_err, ej_err = corner_distance(cv_warp, truth), corner_distance(warp, truth)
        line += f"; vs the truth: OpenCV {cv_err:.2e} px, ecc_jax {ej_err:.2e} px"
        assert max(cv_err, ej_err) <= TRUTH_PX, line
    print(line)
    assert res.status in OK and np.all(np.isfinite(warp)), line
    assert gap <= TOLERANCE_PX, line
    return gap


def assert_misses(warp, reference, what: str):
    """``warp`` (from a left-out or mis-mapped argument) is over MISS_PX off ``reference``."""
    miss = corner_distance(np.asarray(warp), reference)
    print(f"  {what}: {miss:.3g} px off")
    assert not miss <= MISS_PX, f"{what} should land > {MISS_PX} px off, landed {miss:.3g} px off"


# ----------------------------------------------------------------------------- rows
def test_images_and_warp_matrix():
    """templateImage -> template, inputImage -> image, warpMatrix -> init (2x3 accepted)."""
    template, image, truth = make_pair("camera", "affine")
    _, cv_w = cv_find(template, image)
    res = ej_align(template, image, init=offset()[:2])
    assert_same_warp("images + warpMatrix", cv_w, res, truth)
    assert_misses(ej_align(template, image, init=None).warp, cv_w, "ecc_jax from the identity")


@pytest.mark.parametrize("motion", list(CV_MOTION))
def test_motion_type(motion):
    """MOTION_TRANSLATION / EUCLIDEAN / AFFINE / HOMOGRAPHY -> motion="translation" / ..."""
    template, image, truth = make_pair("astronaut", motion, seed=1)
    _, cv_w = cv_find(template, image, motion)
    res = ej_align(template, image, motion=motion)
    assert_same_warp(f"motionType {motion}", cv_w, res, truth)
    A = np.asarray(res.warp)[:2, :2]
    if motion == "translation":
        np.testing.assert_allclose(A, np.eye(2), atol=1e-12)
    elif motion == "euclidean":
        np.testing.assert_allclose(A.T @ A, np.eye(2), atol=1e-12)


@pytest.mark.parametrize(
    ("criteria", "max_iters"),
    [
        ((cv2.TERM_CRITERIA_COUNT, ITERATIONS, 0.0), ITERATIONS),
        ((cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, ITERATIONS, -1.0), ITERATIONS),
        ((cv2.TERM_CRITERIA_EPS, 0, -1.0), 200),  # without COUNT OpenCV runs up to 200
    ],
    ids=["COUNT", "COUNT+EPS<0", "EPS<0"],
)
def test_criteria_count(criteria, max_iters):
    """COUNT n (or a negative EPS) -> max_iters=n, tol=0, rho_tol=None: exactly n iterations."""
    template, image, truth = make_pair("coins", "affine", seed=2)
    _, cv_w = cv_find(template, image, criteria=criteria)
    _, cv_fixed = cv_find(template, image, criteria=(cv2.TERM_CRITERIA_COUNT, max_iters, 0.0))
    np.testing.assert_array_equal(cv_w, cv_fixed)  # OpenCV ran max_iters iterations too
    res = ej_align(template, image, max_iters=max_iters, rho_tol=None)
    assert int(res.iterations) == max_iters and res.status == ej.Status.MAX_ITERS
    assert_same_warp(f"criteria {criteria}", cv_w, res, truth)


def opencv_iterations(template, image, warp, limit: int) -> int:
    """How many iterations OpenCV ran to return ``warp``: the first COUNT n that gives it."""
    for n in range(1, limit + 1):
        if np.array_equal(
            cv_find(template, image, criteria=(cv2.TERM_CRITERIA_COUNT, n, 0))[1], warp
        ):
            return n
    raise AssertionError(f"no COUNT <= {limit} reproduces OpenCV's EPS result")


def test_criteria_eps():
    """COUNT|EPS (n, eps) -> max_iters=n, rho_tol=eps: both stop early, at the same step."""
    eps = 1e-3  # findTransformECC's default criteria: (COUNT | EPS, 50, 0.001)
    template, image, truth = make_pair("camera", "affine", seed=3)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, ITERATIONS, eps)
    _, cv_w = cv_find(template, image, criteria=criteria)
    res = ej_align(template, image, rho_tol=eps)
    assert res.status == ej.Status.CONVERGED
    n_cv, n_ej = opencv_iterations(template, image, cv_w, ITERATIONS), int(res.iterations)
    print(f"criteria EPS {eps}: OpenCV stopped after {n_cv} iterations, ecc_jax after {n_ej}")
    assert max(n_cv, n_ej) < ITERATIONS and abs(n_cv - n_ej) <= 1
    assert_same_warp(f"criteria EPS {eps}", cv_w, res, truth)


def test_input_mask():
    """inputMask -> image_mask: a frame with a black, invalid band over part of the template."""
    template, image, truth = make_pair("camera", "affine", seed=4)
    image[:, :48] = 0.0  # e.g. the padding of a frame warped by a previous stage
    valid = np.ones(image.shape, bool)
    valid[:, :50] = False  # OpenCV needs the 2 px margin: it samples the mask by nearest neighbour
    _, cv_w = cv_find(template, image, input_mask=valid.astype(np.uint8) * 255)
    res = ej_align(template, image, image_mask=valid)
    assert_same_warp("inputMask", cv_w, res, truth)
    assert_misses(ej_align(template, image).warp, cv_w, "ecc_jax without the mask")


def test_template_mask():
    """templateMask (findTransformECCWithMask) -> template_mask: an occluder in the template."""
    template, image, truth = make_pair("camera", "affine", seed=5)
    template[10:30, 30:52] = 255.0 - template[10:30, 30:52]  # an occluding object
    valid = np.ones(template.shape, bool)
    valid[8:32, 28:54] = False
    _, cv_w = cv2.findTransformECCWithMask(
        f32(template),
        f32(image),
        valid.astype(np.uint8) * 255,
        None,  # inputMask
        opencv_warp("affine", offset()),
        cv2.MOTION_AFFINE,
        COUNT,
        1,
    )
    res = ej_align(template, image, template_mask=valid)
    assert_same_warp("templateMask", as_3x3(cv_w), res, truth)
    assert_misses(ej_align(template, image).warp, cv_w, "ecc_jax without the mask")


KERNEL_SIZES = (1, 3, 5, 7, 9, 11, 15)


@pytest.mark.parametrize("k", KERNEL_SIZES)
def test_gauss_filt_size_kernel(k):
    """The README's blur_sigma for gaussFiltSize k is the spread of OpenCV's kernel.

    k <= 7: OpenCV's fixed kernels, whose variance is blur_sigma^2; k >= 9: the sampled
    Gaussian of sigma 0.3 ((k - 1) / 2 - 1) + 0.8 (for k = 9 rounded to multiples of 1/256,
    a fixed kernel too). cv2.GaussianBlur(float32, (k, k), sigma=0) applies that kernel.
    """
    sigma, kernel = equivalent_blur_sigma(k), cv2.getGaussianKernel(k, 0).ravel()
    x = np.arange(k) - (k - 1) / 2
    if k <= 7:
        assert (kernel * x**2).sum() == pytest.approx(sigma**2, abs=1e-9)
    else:
        gaussian = np.exp(-0.5 * (x / sigma) ** 2)
        atol = 1 / 256 if k == 9 else 1e-7
        np.testing.assert_allclose(kernel, gaussian / gaussian.sum(), atol=atol)
    impulse = np.zeros((31, 31), np.float32)
    impulse[15, 15] = 1.0
    r = (k - 1) // 2
    response = cv2.GaussianBlur(impulse, (k, k), 0)[15 - r : 16 + r, 15 - r : 16 + r]
    np.testing.assert_allclose(response, np.outer(kernel, kernel), atol=1e-7)


@pytest.mark.parametrize("k", KERNEL_SIZES[1:])
def test_gauss_filt_size_blur(k):
    """ej.gaussian_blur(blur_sigma) reproduces cv2.GaussianBlur(k) on a real image.

    Away from the borders, to 11% (k = 3: a 3-tap kernel against a Gaussian) down to 1%
    (k = 15) of what the blur changes, and better than 0.8 or 1.2 times blur_sigma does.
    """
    image = real_image("camera", IMAGE_SIZE).astype(np.float32)
    inner = np.s_[16:-16, 16:-16]
    sigma = equivalent_blur_sigma(k)
    blurred = cv2.GaussianBlur(image, (k, k), 0)[inner]

    def misfit(s):
        return np.std(np.asarray(ej.gaussian_blur(image, s))[inner] - blurred)

    relative = misfit(sigma) / np.std(image[inner] - blurred)
    print(f"gaussFiltSize {k}: blur_sigma {sigma:.3f}, misfit {relative:.3f} of the blur")
    assert relative <= 0.15
    assert misfit(sigma) < min(misfit(0.8 * sigma), misfit(1.2 * sigma))


@pytest.mark.parametrize("k", [3, 5])
def test_gauss_filt_size(k):
    """gaussFiltSize k -> blur_sigma = equivalent_blur_sigma(k), on a translation.

    OpenCV blurs the template up to its edges (reflecting it there), ecc_jax leaves that
    border out, so with an affine or homography model OpenCV's warp is pulled 0.1-0.8 px
    off the truth (README); a translation is barely pulled, so the two can be compared.
    """
    template, image, truth = make_pair("coins", "translation", seed=6)
    _, cv_w = cv_find(template, image, "translation", gauss=k)
    res = ej_align(template, image, motion="translation", blur_sigma=equivalent_blur_sigma(k))
    assert_same_warp(f"gaussFiltSize {k}", cv_w, res, truth)


# A pair that single-scale ECC does not bring in (a 9, 8 px shift on top of the random
# warp) but two or three pyramid levels do, in both libraries.
PYRAMID_PAIR = dict(name="astronaut", motion="affine", seed=7, shift=(9.0, 8.0), eight_bit=True)


@pytest.mark.parametrize("nlevels", [2, 3])
def test_nlevels(nlevels):
    """ECCParameters.nlevels -> levels (gaussFiltSize 0 -> blur_sigma=0, INTER_LINEAR -> linear)."""
    template, image, truth = make_pair(**PYRAMID_PAIR)
    cv_w = cv_multiscale(template, image, nlevels=nlevels)
    res = ej_align(template, image, levels=nlevels, interpolation="linear")
    assert_same_warp(f"nlevels {nlevels}", cv_w, res, truth)
    assert_misses(cv_multiscale(template, image, nlevels=1), truth, "OpenCV single-scale")
    assert_misses(ej_align(template, image, levels=1).warp, truth, "ecc_jax single-scale")


def test_iters_per_level():
    """ECCParameters.itersPerLevel (finest level first) -> max_iters tuple (coarsest first)."""
    template, image, truth = make_pair(**PYRAMID_PAIR)
    iters = [5, ITERATIONS, 0]  # 5 iterations on the finest level, none on the coarsest
    cv_w = cv_multiscale(template, image, nlevels=3, iters_per_level=iters)
    res = ej_align(template, image, levels=3, max_iters=tuple(reversed(iters)))
    assert_same_warp("itersPerLevel", cv_w, res, truth)
    assert np.asarray(res.level_iterations).tolist() == list(reversed(iters))
    not_reversed = ej_align(template, image, levels=3, max_iters=tuple(iters))
    assert_misses(not_reversed.warp, cv_w, "max_iters in OpenCV's order")


def test_return_value():
    """(retval, warpMatrix) -> res.rho, res.warp; OpenCV raises where ecc_jax sets res.status."""
    template, image, truth = make_pair("coffee", "affine", seed=8)
    cv_rho, cv_w = cv_find(template, image)
    res = ej_align(template, image)
    assert_same_warp("return value", cv_w, res, truth)
    aligned = cv2.warpAffine(
        f32(image),
        f32(res.warp[:2]),
        template.shape[::-1],
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
    )
    assert float(res.rho) == pytest.approx(cv2.computeECC(f32(template), aligned), abs=1e-6)
    assert float(res.rho) == pytest.approx(cv_rho, abs=1e-5)

    flat = np.full_like(template, 100.0)
    with pytest.raises(cv2.error):
        cv_find(flat, image)
    failed = ej_align(flat, image)  # does not raise
    assert failed.status == ej.Status.DEGENERATE and not bool(failed.converged)
    np.testing.assert_array_equal(np.asarray(failed.warp), offset())  # the start, kept
