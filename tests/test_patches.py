"""Non-rigid alignment by patches (:func:`ecc_jax.align_patches`) and :func:`ecc_jax.warp_field`.

A real image (``skimage.data.moon``) deformed by a known smooth non-rigid field (plus a
global rotation and shift, noise, gain and bias) is recovered to 0.1 px RMS inside, where
the global (affine) alignment leaves at least 5 times that; vmap, jit and gradients work
through it; a flat patch falls back to its neighbours.
"""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tifffile
from conftest import real_image
from scipy import ndimage
from skimage import data

import ecc_jax as ej
from ecc_jax import cli
from ecc_jax.patches import patch_centres
from ecc_jax.sampling import template_grid
from ecc_jax.stack.patches import PatchStackAlignment
from ecc_jax.synthetic import nonrigid_pair, nonrigid_stack


def _warp_as_field(W, shape):
    grid = template_grid(shape, jnp.float64)
    return (ej.apply_warp(jnp.asarray(W), grid) - grid).reshape(*shape, 2)


def _rms(field, true, margin):
    error = np.linalg.norm(np.asarray(field) - true, axis=-1)[margin:-margin, margin:-margin]
    return float(np.sqrt(np.mean(error**2)))


# ----------------------------------------------------------------------------- warp_field
@pytest.mark.parametrize("interpolation", ["linear", "cubic"])
def test_warp_field_of_a_warp_is_warp_image(interpolation):
    image = real_image("camera", 64)
    W = np.array([[1.02, -0.05, 3.3], [0.04, 0.97, -2.1], [0.0, 0.0, 1.0]])
    field = _warp_as_field(W, (48, 56))
    out = ej.warp_field(image, field, interpolation=interpolation, fill=-1.0)
    expected = ej.warp_image(image, W, (48, 56), interpolation=interpolation, fill=-1.0)
    np.testing.assert_allclose(out, expected, atol=1e-6)


def test_warp_field_matches_scipy_map_coordinates():
    image = real_image("astronaut", 64)
    rng = np.random.default_rng(0)
    field = rng.uniform(-3, 3, (64, 64, 2))
    out = np.asarray(ej.warp_field(image, field, fill=np.nan))
    y, x = np.mgrid[0:64, 0:64]
    coords = [y + field[..., 1], x + field[..., 0]]  # scipy: (row, col)
    expected = ndimage.map_coordinates(image, coords, order=1, mode="nearest")
    valid = np.isfinite(out)
    assert valid.mean() > 0.8
    np.testing.assert_allclose(out[valid], expected[valid], atol=1e-9)
    inside = (coords[0] >= 0) & (coords[0] <= 63) & (coords[1] >= 0) & (coords[1] <= 63)
    np.testing.assert_array_equal(valid, inside)


def test_warp_field_channels_and_errors():
    image = np.stack([real_image("camera", 32)] * 3, axis=-1)
    out = ej.warp_field(image, np.zeros((16, 20, 2)))
    assert out.shape == (16, 20, 3)
    np.testing.assert_allclose(out, image[:16, :20])
    with pytest.raises(ValueError, match="field must have shape"):
        ej.warp_field(image, np.zeros((16, 20)))


# ----------------------------------------------------------------------------- the field
def test_patch_field_interpolates_centres_and_reproduces_affine_residuals():
    shape, grid = (60, 78), (3, 4)  # evenly spaced centres (16 px across, 15 down)
    centres = patch_centres(shape, grid, 0.5)
    G = np.array([[1.0, 0.01, 2.0], [-0.01, 1.0, -1.0], [0.0, 0.0, 1.0]])
    # Patch warps whose residual over G is an affine function of the centre: the field is
    # then exactly G plus that affine function everywhere (cubic convolution reproduces
    # linear functions, and the extrapolation is linear).
    A = np.array([[0.01, -0.02, 0.5], [0.03, 0.005, -0.3]])

    def residual(p):
        return A[:, :2] @ p + A[:, 2]

    warps = np.tile(G, (*grid, 1, 1))
    for i in range(grid[0]):
        for j in range(grid[1]):
            warps[i, j, :2, 2] += residual(centres[i, j])
    field = np.asarray(ej.patch_field(G, warps, centres, shape))
    y, x = np.mgrid[0 : shape[0], 0 : shape[1]]
    p = np.stack([x, y], axis=-1).astype(float)
    expected = np.asarray(_warp_as_field(G, shape)) + p @ A[:, :2].T + A[:, 2]
    np.testing.assert_allclose(field, expected, atol=1e-9)


# ----------------------------------------------------------------------------- accuracy
@pytest.mark.slow  # the B-spline model's accuracy is checked, faster, in test_freeform.py
def test_recovers_a_known_nonrigid_field_on_a_real_image():
    template, image, true = nonrigid_pair(256, image=data.moon(), seed=1)
    res = ej.align_patches(template, image, grid=(6, 6), motion="affine")
    assert not np.any(res.fallback)
    margin = 32  # half a patch (64 px)
    patches = _rms(res.field, true, margin)
    rigid = _rms(_warp_as_field(res.global_.warp, (256, 256)), true, margin)
    print(f"RMS error inside: patches {patches:.3f} px, global affine {rigid:.3f} px")
    assert patches <= 0.1
    assert rigid >= 5 * patches
    # the aligned image is the image sampled at (x, y) + field
    aligned = np.asarray(ej.warp_field(image, res.field))[margin:-margin, margin:-margin]
    rigid_aligned = np.asarray(ej.warp_image(image, res.global_.warp, (256, 256)))
    inside = template[margin:-margin, margin:-margin]
    rho = np.corrcoef(aligned.ravel(), inside.ravel())[0, 1]
    rho_rigid = np.corrcoef(rigid_aligned[margin:-margin, margin:-margin].ravel(), inside.ravel())
    assert rho > rho_rigid[0, 1]


# ----------------------------------------------------------------------------- transforms
# one static configuration for the small tests (it compiles once): converged to round-off,
# so that finite differences see the solution the implicit adjoint differentiates
SMALL = dict(grid=(3, 3), levels=1, tol=1e-10, max_iters=50)


@pytest.fixture(scope="module")
def small_pairs():
    pairs = [nonrigid_pair(64, amplitude=1.0, seed=s) for s in (0, 1)]
    return tuple(np.stack(x).astype(np.float64) for x in zip(*pairs, strict=True))


@pytest.mark.slow
def test_vmap_and_jit_agree_with_eager(small_pairs):
    templates, images, _ = small_pairs
    one = partial(ej.align_patches, **SMALL)
    eager = [one(t, i) for t, i in zip(templates, images, strict=True)]
    batched = jax.jit(jax.vmap(one))(templates, images)
    assert batched.field.shape == (2, 64, 64, 2) and batched.warps.shape == (2, 3, 3, 3, 3)
    for k in range(2):
        np.testing.assert_allclose(batched.field[k], eager[k].field, atol=1e-8)
        np.testing.assert_array_equal(batched.status[k], eager[k].status)


@pytest.mark.slow  # its compilation takes about a minute on a CPU
def test_gradient_of_the_field_matches_finite_differences(small_pairs):
    template, image = small_pairs[0][0], small_pairs[1][0]
    direction = np.random.default_rng(3).normal(size=image.shape)

    def f(img):
        return ej.align_patches(template, img, **SMALL).field[20:44, 20:44].mean()

    grad = jax.grad(f)(jnp.asarray(image, jnp.float64))
    assert np.all(np.isfinite(grad))
    eps = 1e-3
    fd = (f(image + eps * direction) - f(image - eps * direction)) / (2 * eps)
    np.testing.assert_allclose(np.sum(grad * direction), fd, rtol=0.05, atol=1e-6)


# ----------------------------------------------------------------------------- fallback
def test_a_flat_patch_falls_back_to_its_neighbours(small_pairs):
    templates, images, _ = small_pairs
    template, image = templates[0].copy(), images[0].copy()
    res = ej.align_patches(template, image, **SMALL)
    template[16:48, 16:48] = image[16:48, 16:48] = 100.0  # the centre patch (16..47) is flat
    flat = ej.align_patches(template, image, **SMALL)
    assert bool(flat.fallback[1, 1]) and int(flat.fallback.sum()) == 1
    assert ej.Status.describe(flat.status[1, 1]) == "DEGENERATE"
    neighbours = np.asarray(flat.displacements)[[0, 0, 0, 1, 1, 2, 2, 2], [0, 1, 2, 0, 2, 0, 1, 2]]
    np.testing.assert_allclose(flat.displacements[1, 1], neighbours.mean(axis=0), atol=1e-9)
    c = patch_centres((64, 64), (3, 3))[1, 1]
    np.testing.assert_allclose(
        ej.apply_warp(flat.warps[1, 1], c[None])[0] - c, flat.displacements[1, 1], atol=1e-9
    )
    assert not np.any(res.fallback)


def test_bad_arguments_raise_naming_them():
    t = real_image("camera", 64)
    with pytest.raises(ValueError, match="grid"):
        ej.align_patches(t, t, grid=(0, 2))
    with pytest.raises(ValueError, match="overlap"):
        ej.align_patches(t, t, overlap=-1)
    with pytest.raises(ValueError, match="motion"):
        ej.align_patches(t, t, motion="bendy")
    with pytest.raises(ValueError, match="too small"):
        ej.align_patches(t, t, grid=(16, 16))
    with pytest.raises(TypeError, match="history"):
        ej.align_patches(t, t, history=True)


# ----------------------------------------------------------------------------- stacks
STACK = dict(patches=(2, 2), motion="euclidean", batch_size=2, max_iters=30, progress=False)


class StopRunError(Exception):
    pass


@pytest.mark.slow  # resuming is covered, faster, by test_stack.py and test_stack_freeform.py
def test_align_stack_with_patches_resumes_and_warps_by_the_fields(tmp_path):
    frames, true = nonrigid_stack(5, 64, amplitude=2.0)
    full, part = tmp_path / "full.csv", tmp_path / "part.csv"
    res = ej.align_stack(frames, out=full, **STACK)
    assert isinstance(res, PatchStackAlignment) and res.patch_warps.shape == (5, 2, 2, 3, 3)
    assert res.patch_status.shape == res.patch_rho.shape == res.patch_fallback.shape == (5, 2, 2)
    assert res.settings["patches"] == {
        "grid": [2, 2], "overlap": 0.5, "motion": "translation", "min_rho": 0.5,
        "shape": [64, 64],
    }  # fmt: skip
    one = ej.align_patches(
        frames[0], frames[1], grid=(2, 2), global_motion="euclidean", max_iters=30
    )
    np.testing.assert_allclose(res.field(1), one.field, atol=1e-4)
    errors = [np.abs(res.field(k) - true[k])[16:-16, 16:-16].mean() for k in range(5)]
    assert max(errors) < 0.3

    # interrupted after the first chunk (and with its patch CSV a row ahead), then resumed
    def stop(done, total):
        if done >= 2:
            raise StopRunError

    with pytest.raises(StopRunError):
        ej.align_stack(frames, out=part, callback=stop, **STACK)
    patch_csv = tmp_path / "part.patches.csv"
    rows = (tmp_path / "full.patches.csv").read_text().splitlines()
    patch_csv.write_text("\n".join(rows[:5]) + "\n")  # header lines + 3 frames: 1 ahead
    again = ej.align_stack(frames, out=part, **STACK)
    assert part.read_text() == full.read_text()
    assert patch_csv.read_text() == (tmp_path / "full.patches.csv").read_text()
    np.testing.assert_array_equal(again.patch_warps, res.patch_warps)
    np.testing.assert_array_equal(ej.StackAlignment.from_csv(part).warps, res.warps)

    aligned = np.concatenate(list(ej.warp_stack(frames, res, batch_size=2)))
    expected = ej.warp_field(frames[4], res.field(4))
    np.testing.assert_allclose(aligned[4], expected, atol=1e-2)  # (float32 frames)
    inside = np.s_[16:-16, 16:-16]
    assert (
        np.abs(aligned[4] - frames[0])[inside].mean() < np.abs(frames[4] - frames[0])[inside].mean()
    )

    with pytest.raises(ValueError, match="other settings"):
        ej.align_stack(frames, out=full, **{**STACK, "patches": (3, 3)})
    with pytest.raises(ValueError, match="patches"):
        ej.align_stack(frames, **{**STACK, "patches": {"grid": (2, 2), "size": 3}})


def test_cli_stack_patches(tmp_path, capsys):
    frames, _ = nonrigid_stack(3, 64, amplitude=2.0)
    np.save(tmp_path / "in.npy", frames)
    out = tmp_path / "out.tif"
    args = ["stack", str(tmp_path / "in.npy"), "--out", str(out), "--patches", "2x2"]
    code = cli.main([*args, "--motion", "euclidean", "--max-iters", "30", "--batch-size", "2",
                     "--no-progress"])  # fmt: skip
    assert code == 0
    table = (tmp_path / "out.patches.csv").read_text().splitlines()
    assert table[0].startswith("# ecc_jax.align_stack.patches ") and len(table) == 2 + 3
    assert table[1].split(",")[:3] == ["frame", "p00_m00", "p00_m01"]
    assert tifffile.imread(out).shape == (3, 64, 64)
    assert cli.main([*args[:-1], "4by4"]) == 2
    assert "--patches must look like 4x4" in capsys.readouterr().err
