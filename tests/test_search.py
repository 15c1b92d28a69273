"""Global translation search by masked NCC (ecc_jax.search): brute force, scikit-image parity,
recovery of crops of real images (borders, masks, decoys, gain/bias, colour), jit/vmap, float32,
and a statistical success rate."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from skimage import data
from skimage.feature import match_template

import ecc_jax as ej
from ecc_jax.search import masked_ncc, search_translation

SHAPE, TSHAPE = (120, 150), (40, 32)  # image and template (H, W) of the recovery tests


def brute_force(template, image, tmask, imask, min_overlap):
    """rho of every translation by direct loops (the definition, in numpy)."""
    (Ht, Wt, _), (H, W, _) = template.shape, image.shape
    scores = np.full((H + Ht - 1, W + Wt - 1), -np.inf)
    ys, xs = np.mgrid[0:Ht, 0:Wt]
    for ty in range(-(Ht - 1), H):
        for tx in range(-(Wt - 1), W):
            yi, xi = ys + ty, xs + tx
            v = tmask & (yi >= 0) & (yi < H) & (xi >= 0) & (xi < W)
            v[v] = imask[yi[v], xi[v]]
            if v.sum() < max(min_overlap * tmask.sum(), 2):
                continue
            a, b = template[v], image[yi[v], xi[v]]
            a, b = a - a.mean(0), b - b.mean(0)
            denom = np.sqrt((a * a).sum() * (b * b).sum())
            if denom > 0:  # else a flat side: no score
                scores[ty + Ht - 1, tx + Wt - 1] = (a * b).sum() / denom
    return scores


def scene(colour: bool) -> np.ndarray:
    """A (120, 150) or (120, 150, 3) float64 crop of a real image, 0..255."""
    if colour:
        return data.astronaut()[40:160, 180:330].astype(float)
    return data.camera()[100:220, 180:330].astype(float)


def crop(image, tx, ty, shape=TSHAPE):
    return image[ty : ty + shape[0], tx : tx + shape[1]].copy()


def found(template, image, **kwargs):
    translation, score = search_translation(template, image, **kwargs)
    return tuple(np.asarray(translation).astype(int)), float(score)


# ----------------------------------------------------------------------------- the NCC map
@pytest.mark.parametrize("min_overlap", [0.0, 0.5])
@pytest.mark.parametrize("colour", [False, True])
def test_ncc_map_matches_brute_force(colour, min_overlap):
    rng = np.random.default_rng(1)
    image = scene(colour)[30:50, 40:63]  # (20, 23)
    template = image[4:16, 6:16] + rng.normal(0, 8, image[4:16, 6:16].shape)  # (12, 10)
    if not colour:
        image, template = image[..., None], template[..., None]
    tmask, imask = rng.random((12, 10)) > 0.2, rng.random((20, 23)) > 0.2
    ref = brute_force(template, image, tmask, imask, min_overlap)
    got = np.asarray(masked_ncc(template, image, tmask, imask, min_overlap=min_overlap))
    assert got.shape == (20 + 12 - 1, 23 + 10 - 1)
    np.testing.assert_array_equal(np.isfinite(got), np.isfinite(ref))
    np.testing.assert_allclose(got[np.isfinite(ref)], ref[np.isfinite(ref)], atol=1e-9)


def test_ncc_map_matches_skimage_match_template():
    image = scene(False)[:60, :70]
    template = image[11:35, 23:43] + np.random.default_rng(0).normal(0, 10, (24, 20))
    ref = match_template(image, template)  # (H - Ht + 1, W - Wt + 1), ref[ty, tx]
    got = np.asarray(masked_ncc(template, image))
    np.testing.assert_allclose(got[23 : 23 + ref.shape[0], 19 : 19 + ref.shape[1]], ref, atol=1e-9)


# ----------------------------------------------------------------------------- recovery
@pytest.mark.parametrize("colour", [False, True])
@pytest.mark.parametrize("tx, ty", [(0, 0), (118, 80), (0, 80), (117, 1), (61, 37)])
def test_finds_crop_at_known_offset(colour, tx, ty):
    image = scene(colour)
    template = crop(image, tx, ty)
    assert found(template, image) == ((tx, ty), pytest.approx(1.0, abs=1e-9))
    assert found(template, 2 * image + 30)[0] == (tx, ty)  # gain and bias


@pytest.mark.parametrize("colour", [False, True])
def test_template_partly_outside_the_image(colour):
    image = scene(colour)
    tx, ty = -12, 10  # the template's first 12 columns lie left of the image: 62.5% overlap
    template = np.random.default_rng(2).uniform(0, 255, TSHAPE + image.shape[2:])
    template[:, 12:] = image[ty : ty + 40, :20]
    assert found(template, image) == ((tx, ty), pytest.approx(1.0, abs=1e-9))
    assert found(template, image, min_overlap=0.7)[0] != (tx, ty)


@pytest.mark.parametrize("colour", [False, True])
def test_masked_template_with_a_hole(colour):
    image = scene(colour)
    template = crop(image, 45, 60)
    template[10:25, 8:20] = 255.0  # a foreign object over the template
    hole = np.ones(TSHAPE, bool)
    hole[10:25, 8:20] = False
    assert found(template, image, template_mask=hole) == ((45, 60), pytest.approx(1.0, abs=1e-9))


@pytest.mark.parametrize("colour", [False, True])
def test_image_mask_hides_a_decoy(colour):
    image = scene(colour)
    template = crop(image, 20, 15) + np.random.default_rng(3).normal(0, 5, TSHAPE + image.shape[2:])
    image[70:110, 100:132] = template  # an exact copy (a decoy) beats the noisy original
    assert found(template, image)[0] == (100, 70)
    valid = np.ones(SHAPE, bool)
    valid[70:110, 100:132] = False
    assert found(template, image, image_mask=valid)[0] == (20, 15)


def test_no_admissible_translation():
    image = scene(False)
    translation, score = search_translation(np.full(TSHAPE, 7.0), image)  # a flat template
    assert float(score) == -np.inf
    np.testing.assert_array_equal(translation, [0.0, 0.0])
    assert np.all(np.asarray(masked_ncc(np.full(TSHAPE, 7.0), image)) == -np.inf)


# ----------------------------------------------------------------------------- jit, vmap, dtypes
def test_jit_and_vmap_match_a_loop():
    names, offsets = ("camera", "coins", "moon"), [(5, 9), (70, 33), (111, 78)]
    images = np.stack([getattr(data, n)()[:120, :150].astype(float) for n in names])
    templates = np.stack([crop(img, *o) for img, o in zip(images, offsets, strict=True)])
    masks = np.ones((3,) + TSHAPE, bool)
    masks[:, :5] = False
    loop = [search_translation(t, i, m) for t, i, m in zip(templates, images, masks, strict=True)]
    batched = jax.vmap(search_translation)(templates, images, masks)
    jitted = jax.jit(search_translation)(templates[1], images[1], masks[1])
    np.testing.assert_array_equal(batched[0], np.stack([t for t, _ in loop]))
    np.testing.assert_allclose(batched[1], np.stack([s for _, s in loop]), atol=1e-12)
    np.testing.assert_array_equal(jitted[0], loop[1][0])
    np.testing.assert_array_equal(batched[0], np.array(offsets, float))
    maps = jax.vmap(masked_ncc)(templates, images, masks)
    np.testing.assert_allclose(maps[2], masked_ncc(templates[2], images[2], masks[2]), atol=1e-12)


def test_float32_finds_the_same_peak():
    image = data.camera().astype(float)
    template = image[200:328, 230:358] + np.random.default_rng(4).normal(0, 5, (128, 128))
    t32, i32 = template.astype(np.float32), image.astype(np.float32)
    translation, score = search_translation(t32, i32)
    assert translation.dtype == jnp.float32 and score.dtype == jnp.float32
    np.testing.assert_array_equal(translation, [230.0, 200.0])
    s32, s64 = np.asarray(masked_ncc(t32, i32)), np.asarray(masked_ncc(template, image))
    np.testing.assert_array_equal(np.isfinite(s32), np.isfinite(s64))
    np.testing.assert_allclose(s32[np.isfinite(s64)], s64[np.isfinite(s64)], atol=1e-3)


# ----------------------------------------------------------------------------- success rate
def success_rate(cases: int, dtype, seed: int = 0) -> float:
    """128x128 templates of camera at random subpixel offsets (+-40 px from the centre) + noise."""
    rng = np.random.default_rng(seed)
    image = jnp.asarray(data.camera(), dtype)
    search = jax.jit(search_translation)
    hits = 0
    for _ in range(cases):
        t = 192 + rng.uniform(-40, 40, 2)  # (tx, ty) of the template's top-left pixel
        W = np.array([[1.0, 0, t[0]], [0, 1.0, t[1]]], dtype)
        template = ej.warp_image(image, W, (128, 128)) + rng.normal(0, 5, (128, 128)).astype(dtype)
        translation, _ = search(template, image)
        hits += np.max(np.abs(np.asarray(translation) - t)) <= 1
    return hits / cases


def test_success_rate_on_random_subpixel_offsets():
    assert success_rate(100, np.float64) >= 0.99


@pytest.mark.slow
def test_success_rate_on_random_subpixel_offsets_many_float32():
    assert success_rate(1000, np.float32, seed=1) >= 0.99


# ----------------------------------------------------------------------------- errors
def test_input_errors():
    image = scene(False)
    with pytest.raises(ValueError, match="min_overlap must be in"):
        masked_ncc(crop(image, 0, 0), image, min_overlap=1.5)
    with pytest.raises(ValueError, match="same number of channels"):
        search_translation(crop(scene(True), 0, 0), image)
    with pytest.raises(ValueError, match="template_mask must have shape"):
        search_translation(crop(image, 0, 0), image, np.ones((3, 3), bool))
    with pytest.raises(ValueError, match="image must have shape"):
        search_translation(crop(image, 0, 0), image[0])
