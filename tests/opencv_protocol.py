"""OpenCV's own ECC accuracy tests (``modules/video/test/test_ecc.cpp``), ported.

OpenCV's protocol: a grey image resized to 216x216 is warped with ``WARP_INVERSE_MAP``
into a 200x200 template, so that ``template(x) = image(W x)`` (ecc_jax's and OpenCV's
warp convention); ``findTransformECC(template, image)`` runs 50 iterations from the
identity (``epsilon < 0``) and passes when the RMS of the warp matrix entries (2x3, or
3x3 for homographies) against ``W`` is at most 0.1. The true warps:

* translation: ``tx, ty ~ U(10, 20)`` px;
* euclidean: rotation ``pi/30 + U(-2, 2)`` degrees and a translation as above;
* affine: diagonal ``1 - U(-0.05, 0.05)``, off-diagonal ``U(-0.03, 0.03)``, translation;
* homography: the affine one plus perspective terms ``U(1e-4, 3e-4)``.

The Mask test uses translations: the image's bottom-right ninth is zeroed and masked out
(``inputMask``); then a template mask with a central hole is added
(``findTransformECCWithMask``); then OpenCV's prefilter is turned off
(``gaussFiltSize=1``). OpenCV chains these three runs, each starting from the last one's
warp; here each starts from the identity, which is stricter.

OpenCV runs one case per motion with a fixed RNG on its ``fruits.png``; here every
variant gets ``n`` cases per ``skimage.data`` image from a seeded numpy generator.

Also the paper's protocol (Sec. IV, ``ej.experiments.make_pairs``: a 100x100 target in
``camera``, sigma_i = 8, affine, the start at the target's position) with
``cv2.findTransformECC``'s defaults (50 iterations, stop at |delta rho| < 0.001,
gaussFiltSize 5): ``paper_pairs``, ``opencv_paper_warps``, ``paper_errors`` (eq. 27).

Shared by ``tests/test_defaults.py`` and ``benchmarks/bench_defaults.py``.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from skimage import data

import ecc_jax as ej
from ecc_jax import experiments

IMAGE_SIZE = 216
TEMPLATE_SIZE = 200
ITERATIONS = 50
MAX_RMS = 0.1
MOTIONS = ("translation", "euclidean", "affine", "homography")
MASK_VARIANTS = ("mask", "mask+template", "mask+template+no-blur")
VARIANTS = MOTIONS + MASK_VARIANTS
CV_MOTION = {
    "translation": cv2.MOTION_TRANSLATION,
    "euclidean": cv2.MOTION_EUCLIDEAN,
    "affine": cv2.MOTION_AFFINE,
    "homography": cv2.MOTION_HOMOGRAPHY,
}
CV_DEFAULT_BLUR = 5  # findTransformECC's default gaussFiltSize


class Case(NamedTuple):
    """One test case: float32 images, the true 3x3 warp, uint8 masks or None."""

    template: np.ndarray  # (200, 200)
    image: np.ndarray  # (216, 216)
    warp: np.ndarray  # (3, 3) template -> image
    image_mask: np.ndarray | None  # (216, 216), non-zero = valid
    template_mask: np.ndarray | None  # (200, 200)


def motion_of(variant: str) -> str:
    """The motion model a variant aligns with (the mask variants use translations)."""
    return variant if variant in MOTIONS else "translation"


def grey_image(name: str) -> np.ndarray:
    """``skimage.data.<name>()`` as 8-bit grey, resized to 216x216 as OpenCV's test does."""
    img = getattr(data, name)()
    if img.ndim == 3:
        img = cv2.cvtColor(np.ascontiguousarray(img[..., :3]), cv2.COLOR_RGB2GRAY)
    if img.dtype != np.uint8:
        img = np.round(255 * img / img.max()).astype(np.uint8)
    size = (IMAGE_SIZE, IMAGE_SIZE)
    return cv2.resize(img, size, interpolation=cv2.INTER_LINEAR_EXACT)


def true_warp(motion: str, rng: np.random.Generator) -> np.ndarray:
    """A random warp of ``motion`` drawn as test_ecc.cpp draws it, (3, 3) float32."""
    u = rng.uniform
    W = np.eye(3)
    W[:2, 2] = u(10, 20), u(10, 20)
    if motion == "euclidean":
        angle = np.pi / 30 + np.pi * u(-2, 2) / 180
        W[:2, :2] = [[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]
    elif motion in ("affine", "homography"):
        W[:2, :2] = [[1 - u(-0.05, 0.05), u(-0.03, 0.03)], [u(-0.03, 0.03), 1 - u(-0.05, 0.05)]]
    if motion == "homography":
        W[2, :2] = u(1e-4, 3e-4), u(1e-4, 3e-4)
    return W.astype(np.float32)


def cases(image_name: str, variant: str, n: int, seed: int) -> list[Case]:
    """``n`` cases of ``variant`` on one image."""
    rng = np.random.default_rng(seed)
    img = grey_image(image_name)
    size = (TEMPLATE_SIZE, TEMPLATE_SIZE)
    flags = cv2.INTER_LINEAR + cv2.WARP_INVERSE_MAP
    out = []
    for _ in range(n):
        W = true_warp(motion_of(variant), rng)
        if variant == "homography":
            template = cv2.warpPerspective(img, W, size, flags=flags)
        else:
            template = cv2.warpAffine(img, W[:2], size, flags=flags)
        image, image_mask, template_mask = img.astype(np.float32), None, None
        if variant in MASK_VARIANTS:
            corner = slice(IMAGE_SIZE * 2 // 3, None)
            image_mask = np.ones(img.shape, np.uint8)
            image_mask[corner, corner] = 0
            image[corner, corner] = 0
        if variant != "mask" and variant in MASK_VARIANTS:
            hole = slice(TEMPLATE_SIZE // 3, TEMPLATE_SIZE * 2 // 3)
            template_mask = np.ones(size, np.uint8)
            template_mask[hole, hole] = 0
        template = template.astype(np.float32)
        out.append(Case(template, image, W.astype(np.float64), image_mask, template_mask))
    return out


def warp_rms(warp: np.ndarray, truth: np.ndarray, motion: str) -> float:
    """RMS of the warp matrix entries against the truth (2x3, or 3x3 for homographies)."""
    rows = 3 if motion == "homography" else 2
    diff = np.asarray(warp, np.float64)[:rows] - np.asarray(truth, np.float64)[:rows]
    return float(np.sqrt(np.mean(diff**2)))


def opencv_rms(case: Case, variant: str) -> float:
    """OpenCV with its defaults (but the test's 50 iterations, no early stop); inf if it raises."""
    motion = motion_of(variant)
    warp = np.eye(3, dtype=np.float32) if motion == "homography" else np.eye(2, 3, dtype=np.float32)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, ITERATIONS, -1)
    blur = 1 if variant.endswith("no-blur") else CV_DEFAULT_BLUR
    try:
        if case.template_mask is None:
            _, warp = cv2.findTransformECC(
                case.template, case.image, warp, CV_MOTION[motion], criteria, case.image_mask, blur
            )
        else:
            _, warp = cv2.findTransformECCWithMask(
                case.template,
                case.image,
                case.template_mask,
                case.image_mask,
                warp,
                CV_MOTION[motion],
                criteria,
                blur,
            )
    except cv2.error:
        return np.inf
    return warp_rms(warp, case.warp, motion)


def ecc_jax_rms(case_list: list[Case], variant: str, **options) -> np.ndarray:
    """``ej.align_batch`` (its defaults, or ``options``) on cases of one variant, which share
    shapes and masks: the warp RMS per case, inf where the status is a failure."""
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
        **options,
    )
    ok = np.asarray(res.status) <= ej.Status.MAX_ITERS
    warps = np.asarray(res.warp)
    rms = [warp_rms(w, c.warp, motion) for w, c in zip(warps, case_list, strict=True)]
    return np.where(ok, rms, np.inf)


# ----------------------------------------------------------------------------- the paper's protocol
SIGMAS_P = (2.0, 6.0, 10.0, 14.0)
T_MSD = 1.0  # px^2: a pair converged when its eq. (27) error is at most this
CV_DEFAULT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 0.001)


def paper_pairs(sigma_p: float, n: int) -> experiments.Pairs:
    """``n`` float32 pairs of the paper's protocol at ``sigma_p`` (key ``10 sigma_p``).

    One crop margin for every sigma_p (the widest one's), so every run has one shape.
    """
    camera = data.camera().astype(np.float32)
    margin = experiments.default_margin(max(SIGMAS_P))
    key = jax.random.PRNGKey(int(10 * sigma_p))
    pairs = experiments.make_pairs(key, camera, n, sigma_p, margin=margin)
    return jax.tree.map(lambda x: x.astype(jnp.float32), pairs)


def opencv_paper_warps(templates, images, init) -> np.ndarray:
    """cv2.findTransformECC, its defaults, from a 2x3 ``init``: (n, 3, 3), NaN where it raises."""
    warps = []
    for t, i in zip(templates, images, strict=True):
        try:
            _, w = cv2.findTransformECC(t, i, init.copy(), cv2.MOTION_AFFINE, CV_DEFAULT_CRITERIA)
            warps.append(np.vstack([w, [0, 0, 1]]))
        except cv2.error:
            warps.append(np.full((3, 3), np.nan))
    return np.array(warps, np.float32)


def paper_errors(pairs: experiments.Pairs, warps) -> np.ndarray:
    """eq. (27) errors of (n, 3, 3) warps, inf where a warp is not finite."""
    e = jax.vmap(experiments.point_errors, in_axes=(0, 0, None))(warps, pairs.warps, pairs.points)
    return np.nan_to_num(np.asarray(e, np.float64), nan=np.inf)


def opencv_paper_errors(pairs: experiments.Pairs) -> np.ndarray:
    """eq. (27) errors of OpenCV's defaults on ``pairs``."""
    templates, images = np.asarray(pairs.templates), np.asarray(pairs.images)
    return paper_errors(pairs, opencv_paper_warps(templates, images, np.asarray(pairs.init)[:2]))


def ecc_jax_paper_errors(pairs: experiments.Pairs, **options) -> np.ndarray:
    """eq. (27) errors of ``ej.align_batch`` (its defaults, or ``options``) on ``pairs``."""
    res = ej.align_batch(pairs.templates, pairs.images, init=pairs.init, **options)
    ok = np.asarray(res.status) <= ej.Status.MAX_ITERS
    return paper_errors(pairs, np.where(ok[:, None, None], res.warp, np.nan))
