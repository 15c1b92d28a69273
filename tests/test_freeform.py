"""The B-spline free-form motion and its ECC alignment (``ecc_jax.bspline``, ``ecc_jax.freeform``).

The closed forms are checked in float64 against dense references (the basis against a
direct evaluation, the separable sums against the explicit (H W) x N Jacobian); the
alignment against known fields, on a natural scene and on pixel-scale texture; statuses
and errors as the contract says.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ecc_jax as ej
from ecc_jax import freeform
from ecc_jax.bspline import affine_control, bending_energy, bspline_basis, bspline_field
from ecc_jax.freeform import level as freeform_level
from ecc_jax.methods.base import SpdSolver
from ecc_jax.methods.ecc import ecc_perturbation
from ecc_jax.synthetic import nonrigid_pair


def interior_rms(field, true, margin=16):
    error = np.linalg.norm(np.asarray(field) - true, axis=-1)[margin:-margin, margin:-margin]
    return float(np.sqrt(np.mean(error**2)))


def texture_pair(size=128, seed=0, noise=2.0):
    """A SimData-like scene (pixel-scale N(0, 1) texture plus blobs, x10) seen through a
    smooth field: the regime where unfiltered FA-ECC walks off the truth."""
    rng = np.random.default_rng(seed)
    n = size + 64
    base = rng.standard_normal((n, n))
    y, x = np.mgrid[0:n, 0:n]
    for _ in range(12):
        x0, y0, s = rng.integers(n), rng.integers(n), rng.uniform(5, 15)
        base += (
            rng.uniform(1, 5)
            * rng.choice([-1, 1])
            * np.exp(-((x - x0) ** 2 + (y - y0) ** 2) / (2 * s**2))
        )
    spec = dict(amplitude=2.4, wavelength=1.0, rotation=0.0, shift=(0.7, -0.4))
    return nonrigid_pair(size, image=(10 * base).astype(np.float32), noise=noise, **spec)


# ----------------------------------------------------------------------------- the motion
def test_basis_is_the_centred_cubic_bspline():
    B = bspline_basis(33, 4)
    s = 32 / 4
    for k in range(7):
        t = np.abs(np.arange(33) / s - (k - 1))
        direct = np.where(t < 1, (4 - 6 * t**2 + 3 * t**3) / 6, np.clip(2 - t, 0, None) ** 3 / 6)
        np.testing.assert_allclose(B[:, k], direct, atol=1e-15)
    np.testing.assert_allclose(B.sum(axis=1), 1, atol=1e-15)
    assert ((B > 0).sum(axis=1) <= 4).all()


def test_affine_control_reproduces_an_affine_field_exactly():
    A = np.array([[1.02, -0.03, 2.5], [0.015, 0.97, -1.25], [0.0, 0.0, 1.0]])
    field = np.asarray(bspline_field(affine_control(A, (37, 51), (3, 5)), (37, 51)))
    y, x = np.mgrid[0:37, 0:51].astype(float)
    expected = np.stack(
        [A[0, 0] * x + A[0, 1] * y + A[0, 2] - x, A[1, 0] * x + A[1, 1] * y + A[1, 2] - y], -1
    )
    np.testing.assert_allclose(field, expected, atol=1e-10)


def test_bending_energy_is_zero_on_affine_and_positive_otherwise():
    R = bending_energy((6, 7))
    np.testing.assert_allclose(R, R.T)
    c = np.asarray(
        affine_control(np.array([[1.1, 0.2, 3.0], [-0.1, 0.9, 1.0], [0, 0, 1.0]]), (50, 60), (3, 4))
    )
    assert abs(c.reshape(-1) @ R @ c.reshape(-1)) < 1e-9
    bump = np.zeros((6, 7, 2))
    bump[3, 3, 0] = 1.0
    assert bump.reshape(-1) @ R @ bump.reshape(-1) > 1


# ----------------------------------------------------------------------------- the step's sums
def _dense_jacobian(level, gx, gy):
    """(K, N) explicit Jacobian: column (i, j, c) = By_i(y) Bx_j(x) g_c(p), pixel-major."""
    By, Bx = np.asarray(level.By), np.asarray(level.Bx)
    basis = np.einsum("yi,xj->yxij", By, Bx)  # (H, W, ny, nx)
    columns = np.stack([basis * gx[..., None, None], basis * gy[..., None, None]], axis=-1)
    return columns.reshape(gx.size, -1)


@pytest.mark.parametrize("masked", [False, True], ids=["no-mask", "mask"])
def test_sampling_is_the_library_sampler(masked):
    """The step's own bilinear sampler against ``ej.sampling.sample``: inside, on pixel
    centres of the last row and column (zero-weight taps beyond them), and outside."""
    rng = np.random.default_rng(3)
    image = jnp.asarray(rng.normal(size=(20, 24, 3)))
    mask = jnp.asarray(rng.random((20, 24)) > 0.1) if masked else None
    edges = [[23, 5], [0, 19], [23, 19], [23.5, 3], [4, 19.25], [-0.25, 7], [7, -1e-9]]
    points = np.concatenate([rng.uniform([-1.5, -1.5], [24.5, 20.5], (500, 2)), edges])
    source = freeform_level.source_of(image, mask)
    values, valid = freeform_level.sample_bilinear(source, jnp.asarray(points))
    centred = jnp.moveaxis(source.planes[:, 1:-1, 1:-1], 0, -1)  # less its mean, 0 if invalid
    expected, expected_valid = ej.sampling.sample(centred, points, mask=mask)
    np.testing.assert_array_equal(valid, expected_valid)
    assert 0 < int(valid.sum()) < len(points)
    np.testing.assert_allclose(values.T[valid], expected[valid], rtol=1e-12, atol=1e-12)


def test_separable_sums_equal_the_dense_jacobian_ones():
    template, image, _ = nonrigid_pair(48, amplitude=1.0)
    t, i = jnp.asarray(template, jnp.float64)[..., None], jnp.asarray(image, jnp.float64)[..., None]
    level = freeform.template_levels(t, None, (2, 3), 1, 0.8, 0.0)[0]
    blurred = freeform._pyramid(i, jnp.ones((48, 48), bool), 0.8, 1)[0][0]
    source = freeform_level.source_of(blurred, None)
    control = jnp.asarray(np.random.default_rng(1).normal(0, 0.5, (5, 6, 2)))
    sums = freeform_level.step_sums(level, source, control)

    warped, valid = freeform_level.warped_at(level, source, control)
    gx, gy = (np.asarray(g[0]) for g in freeform_level.image_gradients(warped))
    valid = np.array(valid)
    pad = np.pad(valid, 1)
    valid &= pad[1:-1, :-2] & pad[1:-1, 2:] & pad[:-2, 1:-1] & pad[2:, 1:-1]
    a = np.asarray(level.template[0])[valid]
    b = np.asarray(warped[0])[valid]
    a, b = a - a.mean(), b - b.mean()
    G = _dense_jacobian(level, gx, gy)[valid.ravel()]
    np.testing.assert_allclose(sums.G_a, G.T @ a, rtol=1e-10, atol=1e-8)
    np.testing.assert_allclose(sums.G_b, G.T @ b, rtol=1e-10, atol=1e-8)
    np.testing.assert_allclose([sums.a_dot_b, sums.b_norm2], [a @ b, b @ b], rtol=1e-12)
    assert int(sums.n_valid) == valid.sum()


def test_template_hessian_is_the_centred_dense_gram_matrix():
    template, _, _ = nonrigid_pair(40)
    t = jnp.asarray(template, jnp.float64)[..., None]
    mask = jnp.ones((40, 40), bool)
    level = freeform_level.template_level(t, mask, (39 / 2, 39 / 2), (2, 2), 0.0)
    gx, gy = np.gradient(np.asarray(t[..., 0]), axis=1), np.gradient(np.asarray(t[..., 0]), axis=0)
    G = _dense_jacobian(level, gx, gy)
    G = G - G.mean(axis=0)
    H = G.T @ G
    H += freeform_level.HESSIAN_DAMPING * np.mean(np.diag(H)) * np.eye(H.shape[0])
    L, scale = np.asarray(level.hessian.factor), np.asarray(level.hessian.scale)
    np.testing.assert_allclose(np.outer(scale, scale) * (L @ L.T), H, rtol=1e-9, atol=1e-6)


def test_the_fixed_point_does_not_depend_on_the_hessian():
    """Theorem I's step vanishes where ``G^T b = lambda G^T a`` with ``lambda = ||b||^2 /
    a^T b`` (the correlation's stationary point), whatever SPD Hessian it is given: so the
    template's Hessian changes the rate, not the answer."""
    rng = np.random.default_rng(0)
    G_a = 0.05 * rng.normal(size=12)
    a_dot_b, b_norm2 = 0.9, 1.53  # lambda = 1.7
    for _ in range(3):
        M = rng.normal(size=(12, 12))
        hessian = SpdSolver.of(jnp.asarray(M @ M.T + 12 * np.eye(12)))
        dp, defined = ecc_perturbation(a_dot_b, b_norm2, G_a, 1.7 * G_a, hessian)
        assert bool(defined) and float(jnp.abs(dp).max()) < 1e-12
        moved, _ = ecc_perturbation(a_dot_b, b_norm2, G_a, 1.6 * G_a, hessian)
        assert float(jnp.abs(moved).max()) > 1e-4


# ----------------------------------------------------------------------------- alignment
def test_recovers_a_smooth_field_on_a_natural_scene():
    template, image, true = nonrigid_pair(128)  # up to ~4 px, rotation and shift included
    res = ej.align_freeform(template, image, grid=(3, 3))
    assert res.status == ej.Status.CONVERGED
    assert interior_rms(res.field, true) < 0.1
    rigid = ej.align(template, image).warp
    rigid_field = np.asarray(bspline_field(affine_control(rigid, (128, 128), (3, 3)), (128, 128)))
    assert interior_rms(res.field, true) < interior_rms(rigid_field, true) / 5


def test_recovers_a_smooth_field_on_pixel_scale_texture():
    template, image, true = texture_pair()
    res = ej.align_freeform(template, image, grid=(3, 3))
    assert ej.Status.ok(res.status)
    assert interior_rms(res.field, true) < 0.1


def test_an_affine_start_is_taken_exactly():
    template, image, _ = nonrigid_pair(96)
    A = np.array([[1.0, 0.01, 1.5], [-0.01, 1.0, -1.0], [0.0, 0.0, 1.0]])
    res = ej.align_freeform(template, image, grid=(2, 2), init=A, max_iters=0)
    assert res.status == ej.Status.MAX_ITERS
    np.testing.assert_allclose(res.control, affine_control(A, (96, 96), (2, 2)), atol=1e-12)


def test_search_start_takes_a_large_motion():
    """10 px of shift (and a 1 degree turn) is beyond the pyramid's reach from the identity:
    the translation search's start brings it in."""
    template, image, true = nonrigid_pair(128, shift=(10.0, 7.0), seed=3)
    res = ej.align_freeform(template, image, grid=(3, 3), init="search")
    assert res.status == ej.Status.CONVERGED
    assert interior_rms(res.field, true) < 0.2  # px (from the identity: about 10)
    batch = ej.align_freeform_batch(template, np.stack([image, image]), grid=(3, 3), init="search")
    np.testing.assert_allclose(batch.control[1], res.control, atol=1e-3)  # float32


def test_warp_field_with_the_result_aligns_the_image():
    template, image, _ = nonrigid_pair(96)
    res = ej.align_freeform(template, image, grid=(2, 2))
    aligned = np.asarray(ej.warp_field(image, res.field))
    inside = np.s_[12:-12, 12:-12]
    before = np.corrcoef(template[inside].ravel(), image[inside].ravel())[0, 1]
    after = np.corrcoef(template[inside].ravel(), aligned[inside].ravel())[0, 1]
    assert after > 0.99 > before


def test_colour_images_align_on_all_channels():
    template, image, true = nonrigid_pair(96)
    colour = np.stack([template, 0.5 * template + 20, 255 - template], -1)
    seen = np.stack([image, 0.5 * image + 20, 255 - image], -1)
    res = ej.align_freeform(colour, seen, grid=(2, 2))
    assert ej.Status.ok(res.status) and interior_rms(res.field, true) < 0.15


def test_masks_exclude_pixels():
    template, image, true = nonrigid_pair(96)
    spoiled = image.copy()
    spoiled[:, :30] = 0.0  # a dead band in the image
    mask = np.ones(image.shape, bool)
    mask[:, :30] = False
    res = ej.align_freeform(template, spoiled, grid=(2, 2), image_mask=mask)
    assert ej.Status.ok(res.status)
    error = np.linalg.norm(np.asarray(res.field) - true, axis=-1)[12:-12, 40:-12]
    assert np.sqrt(np.mean(error**2)) < 0.15


def test_batch_matches_one_by_one_and_vmap():
    template, image, _ = nonrigid_pair(64)
    _, other, _ = nonrigid_pair(64, seed=3, amplitude=2.0)
    template, images = template.astype(np.float64), np.stack([image, other]).astype(np.float64)
    batch = ej.align_freeform_batch(template, images, grid=(2, 2))
    mapped = jax.vmap(lambda i: ej.align_freeform(template, i, grid=(2, 2)))(jnp.asarray(images))
    for k in range(2):
        one = ej.align_freeform(template, images[k], grid=(2, 2))
        np.testing.assert_allclose(batch.field[k], one.field, atol=1e-9)
        np.testing.assert_allclose(mapped.field[k], one.field, atol=1e-9)
        assert int(batch.status[k]) == int(one.status)


def test_float32_inputs_compute_in_float32():
    template, image, true = nonrigid_pair(96)
    res = ej.align_freeform(template.astype(np.float32), image.astype(np.float32), grid=(2, 2))
    assert res.field.dtype == jnp.float32 and interior_rms(res.field, true) < 0.15


# ----------------------------------------------------------------------------- statuses
def test_flat_image_is_degenerate():
    template, _, _ = nonrigid_pair(64)
    res = ej.align_freeform(template, np.full((64, 64), 7.0), grid=(2, 2))
    assert res.status == ej.Status.DEGENERATE


def test_nan_image_is_nonfinite():
    template, image, _ = nonrigid_pair(64)
    image = image.copy()
    image[30:34, 30:34] = np.nan
    res = ej.align_freeform(template, image, grid=(2, 2))
    assert res.status == ej.Status.NONFINITE
    assert np.isfinite(np.asarray(res.field)).all()


def test_empty_mask_is_no_overlap():
    template, image, _ = nonrigid_pair(64)
    res = ej.align_freeform(template, image, grid=(2, 2), image_mask=np.zeros((64, 64), bool))
    assert res.status == ej.Status.NO_OVERLAP


def test_unrelated_images_never_pass_as_converged_to_a_runaway():
    template, _, _ = nonrigid_pair(64)
    noise = np.random.default_rng(0).normal(0, 1, (64, 64))
    res = ej.align_freeform(template, noise, grid=(2, 2))
    moved = np.abs(np.asarray(res.field)).max()
    assert res.status != ej.Status.CONVERGED or moved < 16


# ----------------------------------------------------------------------------- gradients
def _shifted_scene(s):
    """A smooth synthetic scene (64, 64) shifted by s = (sx, sy) px, differentiable in s."""
    y, x = jnp.meshgrid(*(jnp.arange(64.0) for _ in range(2)), indexing="ij")
    x, y = x - s[0], y - s[1]
    pattern = jnp.sin(0.31 * x) * jnp.cos(0.23 * y) + 0.6 * jnp.sin(0.17 * (x + 1.7 * y))
    return 50 * (pattern + 0.3 * jnp.cos(0.41 * x - 0.2 * y)) + 100


def test_implicit_gradients_match_finite_differences():
    """d(mean field, rho) / d(shift of the image): forward and reverse mode by the implicit
    function theorem at the finest level's fixed point, against central differences (float64:
    the tests run with jax_enable_x64)."""
    template = _shifted_scene(jnp.zeros(2))

    def outputs(s):
        res = ej.align_freeform(template, _shifted_scene(s), grid=(2, 2), tol=1e-6)
        inside = res.field[16:-16, 16:-16]
        return jnp.stack([inside[..., 0].mean(), inside[..., 1].mean(), res.rho])

    s = jnp.array([0.7, -0.4])
    forward, reverse = jax.jacfwd(outputs)(s), jax.jacrev(outputs)(s)
    h = 1e-4
    fd = [(outputs(s + h * e) - outputs(s - h * e)) / (2 * h) for e in jnp.eye(2)]
    fd = np.stack(fd, axis=1)
    np.testing.assert_allclose(forward, fd, atol=1e-6)
    np.testing.assert_allclose(reverse, forward, atol=1e-10)
    np.testing.assert_allclose(forward[:2], np.eye(2), atol=0.01)  # the field follows the shift


def test_a_failed_pair_has_zero_finite_gradients():
    template = _shifted_scene(jnp.zeros(2))

    def total(image):
        res = ej.align_freeform_batch(template, image, grid=(2, 2))
        return jnp.sum(res.field) + jnp.sum(res.rho)

    images = jnp.stack([_shifted_scene(jnp.array([0.5, 0.2])), jnp.full((64, 64), 7.0)])
    statuses = ej.align_freeform_batch(template, images, grid=(2, 2)).status
    assert statuses.tolist() == [ej.Status.CONVERGED, ej.Status.DEGENERATE]
    grad = jax.grad(total)(images)
    assert np.all(np.isfinite(grad)) and not np.any(grad[1]) and np.any(grad[0])


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"grid": (0, 2)}, "grid"),
        ({"grid": 3}, "grid"),
        ({"levels": 5}, "levels"),
        ({"blur_sigma": -1.0}, "blur_sigma"),
        ({"max_iters": 2.5}, "max_iters"),
        ({"init": np.zeros((4, 4, 2))}, "init"),
        ({"init": "seek"}, "init"),
        ({"image_mask": np.ones((5, 5), bool)}, "image_mask"),
        ({"smoothness": -1}, "smoothness"),
    ],
)
def test_bad_arguments_raise_naming_them(kwargs, match):
    template, image, _ = nonrigid_pair(64)
    with pytest.raises((ValueError, TypeError), match=match):
        ej.align_freeform(template, image, **{"grid": (2, 2), **kwargs})


def test_bad_batches_raise_naming_them():
    template, image, _ = nonrigid_pair(64)
    with pytest.raises(ValueError, match="images"):
        ej.align_freeform_batch(template, image)
    with pytest.raises(ValueError, match="init"):
        ej.align_freeform_batch(template, image[None], grid=(2, 2), init=np.zeros((3, 5, 5, 2)))
    with pytest.raises(TypeError, match="blur"):
        ej.align_freeform_batch(template, image[None], blur=1.0)
    with pytest.raises(ValueError, match="channels"):
        ej.align_freeform(np.stack([template] * 3, -1), image)
