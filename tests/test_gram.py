"""The forward steps' Gram pass: the compiled CPU kernel against the pure-JAX reference.

Both implement one contract (``ecc_jax.gram``); the kernel takes the gradients from the
image's taps and the Jacobian from dW/dp, the reference samples gradient planes and uses
the closed-form Jacobians, so agreement checks both. Real images, every motion model,
masks on both sides (with NaN in the masked-out image), colour, edge points, batching and
derivatives. The kernel runs through :func:`gram.forward_gram` and :func:`gram.correlation_at`
on the CPU, and each comparison checks that the compiled program calls it.

Without the kernel these tests skip, with the reason; where a C++ compiler is at hand, a
kernel that is not in use is a failed build, and one test says so.
"""

import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import real_image

from ecc_jax import gram
from ecc_jax.objective import build_problem, correlation
from ecc_jax.warps import MOTIONS

needs_kernel = pytest.mark.skipif(
    not gram.kernel_available(), reason=f"no compiled kernel: {gram.kernel_missing_reason()}"
)


def test_the_kernel_is_in_use_where_a_compiler_is():
    if os.environ.get("ECC_JAX_CPU_KERNEL") == "0":
        pytest.skip("the kernel is turned off (ECC_JAX_CPU_KERNEL=0)")
    if shutil.which("c++") is None:
        pytest.skip("no C++ compiler: ecc_jax installs without its kernel")
    assert gram.kernel_available(), (
        f"a C++ compiler is here but the kernel is not: {gram.kernel_missing_reason()}"
    )


@pytest.fixture(autouse=True, scope="module")
def _on_the_cpu():
    """The kernel is the CPU's: elsewhere forward_gram would run the reference."""
    with jax.default_device(jax.devices("cpu")[0]):
        yield


def on_the_kernel(f, *args):
    """``jax.jit(f)(*args)``, checking that the compiled program calls the kernel."""
    lowered = jax.jit(f).lower(*args)
    assert "ecc_jax_forward_gram" in lowered.as_text(), "the kernel was not called"
    return lowered.compile()(*args)


IMAGE = real_image("camera", 96)
TEMPLATE = IMAGE[20:70, 15:75]
IMAGE_VARIANTS = (IMAGE, IMAGE[:, ::-1], IMAGE[::-1])
C, S = np.cos(0.05), np.sin(0.05)
# A warp of each model that moves the template about inside the image.
WARPS = {
    "translation": [[1, 0, 14.3], [0, 1, 19.6], [0, 0, 1]],
    "euclidean": [
        [np.cos(0.05), -np.sin(0.05), 16.2],
        [np.sin(0.05), np.cos(0.05), 18.4],
        [0, 0, 1],
    ],
    "similarity": [[1.03, -0.04, 14.8], [0.04, 1.03, 18.9], [0, 0, 1]],
    "affine": [[1.02, 0.03, 14.7], [-0.02, 0.98, 20.2], [0, 0, 1]],
    "homography": [[1.01, 0.02, 15.1], [-0.01, 0.99, 19.3], [2e-4, -1e-4, 1]],
}


def problem(template, image, template_mask=None, image_mask=None, dtype=np.float64):
    return build_problem(
        jnp.asarray(template if template.ndim == 3 else template[..., None], dtype),
        jnp.asarray(image if image.ndim == 3 else image[..., None], dtype),
        template_mask,
        image_mask,
        blur_sigma=0.0,
        interpolation="linear",
        image_gradients_needed=True,
        template_gradients_needed=False,
    )


def both(prob, motion, W, jacobian=True, offset=90.0, columns=None):
    """(kernel, reference) Gram matrices at warp W; the given columns default to the
    template minus 100."""
    m = MOTIONS[motion]
    p = m.params(jnp.asarray(W, prob.image.dtype))
    t = (prob.template - 100.0).T[:, None] if columns is None else columns
    off = jnp.full((prob.n_channels,), offset, prob.image.dtype)

    def kernel(prob, t, off, p):
        return gram.forward_gram(prob, t, off, m, p, "linear", jacobian)

    expected = gram.reference_gram(prob, t, off, m, p, "linear", jacobian)
    return on_the_kernel(kernel, prob, t, off, p), expected


def assert_close(actual, expected, rtol):
    scale = float(jnp.max(jnp.abs(expected)))
    np.testing.assert_allclose(np.asarray(actual), np.asarray(expected), atol=rtol * scale)


@needs_kernel
@pytest.mark.parametrize("motion", sorted(WARPS))
def test_kernel_matches_reference_for_every_motion(motion):
    actual, expected = both(problem(TEMPLATE, IMAGE), motion, WARPS[motion])
    M = MOTIONS[motion].n_params + 3
    assert actual.shape == (1, M, M)
    assert_close(actual, expected, 1e-12)


@needs_kernel
def test_kernel_matches_reference_with_masks_and_nan_outside_them():
    image = IMAGE.copy()
    image_mask = np.ones(image.shape, bool)
    image_mask[40:55, 30:80] = False
    image[image_mask == 0] = np.nan  # never read with weight: the result stays finite
    template_mask = np.ones(TEMPLATE.shape, bool)
    template_mask[:6] = False
    template = TEMPLATE.copy()
    template[:6] = np.nan
    prob = problem(template, image, template_mask, image_mask)
    actual, expected = both(prob, "affine", WARPS["affine"])
    assert np.isfinite(np.asarray(actual)).all()
    assert_close(actual, expected, 1e-12)
    assert 0 < float(actual[0, -1, -1]) < template_mask.sum()  # the masks removed pixels


@needs_kernel
def test_kernel_matches_reference_in_colour_and_float32():
    rgb = np.stack([IMAGE, IMAGE[::-1], IMAGE.T], axis=-1)
    prob = problem(rgb[20:70, 15:75], rgb, dtype=np.float32)
    actual, expected = both(prob, "homography", WARPS["homography"])
    assert actual.dtype == jnp.float32 and actual.shape == (3, 11, 11)
    assert_close(actual, expected, 2e-6)


@needs_kernel
@pytest.mark.parametrize(
    "shift",
    [
        (96 - 60 - 1, 0),  # template's right column exactly on the image's last column
        (0, 96 - 50 - 1),  # its bottom row exactly on the last row
        (96 - 60 - 0.5, 3.0),  # half a pixel beyond the last column: that column invalid
        (-0.25, -0.75),  # a quarter pixel beyond the first column, 3/4 above the first row
        (-3.0, 50.0),  # far outside on two sides
    ],
)
def test_kernel_matches_reference_at_the_image_edges(shift):
    W = [[1, 0, shift[0]], [0, 1, shift[1]], [0, 0, 1]]
    actual, expected = both(problem(TEMPLATE, IMAGE), "translation", W)
    assert float(actual[0, -1, -1]) == float(expected[0, -1, -1])  # the same valid pixels
    assert_close(actual, expected, 1e-12)


@needs_kernel
def test_kernel_without_the_jacobian_and_at_a_nan_warp():
    prob = problem(TEMPLATE, IMAGE)
    actual, expected = both(prob, "affine", WARPS["affine"], jacobian=False)
    assert actual.shape == (1, 3, 3)
    assert_close(actual, expected, 1e-12)
    nan = np.full((3, 3), np.nan)
    actual, expected = both(prob, "homography", nan)
    np.testing.assert_array_equal(np.asarray(actual), 0)  # no valid pixel, no NaN
    np.testing.assert_array_equal(np.asarray(expected), 0)


@needs_kernel
def test_kernel_with_several_given_columns_in_colour():
    """The inverse steps' pass: P = 7 given columns per channel, no Jacobian."""
    rgb = np.stack([IMAGE, IMAGE[::-1], IMAGE.T], axis=-1)
    prob = problem(rgb[20:70, 15:75], rgb)
    t = prob.template.T  # (3, K)
    columns = jnp.stack([t, t**2 / 100, jnp.sin(t), t[::-1], -t, jnp.cos(t), t / 7], axis=1)
    actual, expected = both(prob, "affine", WARPS["affine"], jacobian=False, columns=columns)
    assert actual.shape == (3, 9, 9)
    assert_close(actual, expected, 1e-12)


@needs_kernel
def test_kernel_under_vmap_broadcasts_shared_inputs():
    """Batched images, masks and warps beside a shared template (the expand_dims rule)."""
    m = MOTIONS["affine"]
    masks = np.ones((3,) + IMAGE.shape, bool)
    masks[1, 30:60, 20:50] = False
    probs = [problem(TEMPLATE, i, None, k) for i, k in zip(IMAGE_VARIANTS, masks, strict=True)]
    images = jnp.stack([prob.image for prob in probs])
    valids = jnp.stack([prob.image_valid for prob in probs])
    t, off = (probs[0].template - 100.0).T[:, None], jnp.array([90.0])
    ps = jnp.stack([m.params(jnp.asarray(WARPS["affine"])) + d for d in (0.0, 0.1, -0.2)])

    def kernel(image, valid, p):
        prob = probs[0]._replace(image=image, image_valid=valid)  # template and grid shared
        return gram.forward_gram(prob, t, off, m, p, "linear")

    def reference(b, p):
        return gram.reference_gram(probs[b], t, off, m, p, "linear")

    batched = on_the_kernel(jax.vmap(kernel), images, valids, ps)
    shared_image = on_the_kernel(
        jax.vmap(kernel, in_axes=(None, None, 0)), images[0], valids[0], ps
    )
    nested = on_the_kernel(
        jax.vmap(jax.vmap(kernel, in_axes=(None, None, 0)), in_axes=(0, 0, None)),
        images,
        valids,
        ps,
    )
    for b in range(3):
        assert_close(batched[b], reference(b, ps[b]), 1e-12)
        assert_close(shared_image[b], reference(0, ps[b]), 1e-12)
        for c in range(3):
            assert_close(nested[b, c], reference(b, ps[c]), 1e-12)


@needs_kernel
def test_kernel_is_repeatable_over_many_chunks():
    """K = 65,536 pixels: several chunks, summed in a fixed order whatever the threads do."""
    image = real_image("astronaut", 256)
    prob = problem(image, image)
    first, expected = both(prob, "affine", [[1.01, 0.01, 1.3], [-0.01, 0.99, 0.7], [0, 0, 1]])
    again, _ = both(prob, "affine", [[1.01, 0.01, 1.3], [-0.01, 0.99, 0.7], [0, 0, 1]])
    np.testing.assert_array_equal(np.asarray(first), np.asarray(again))
    assert_close(first, expected, 1e-12)


@needs_kernel
@pytest.mark.parametrize("lanes", [pytest.param("avx2", marks=pytest.mark.slow), "portable"])
def test_kernel_on_narrower_lanes(lanes):
    """The kernel's other vector paths, chosen by ECC_JAX_CPU_LANES, pass this file's
    comparisons with masks, edges, colour, float32 and several given columns: the portable
    one is what runs off x86 (and "avx2" is it too on a CPU without AVX2)."""
    chosen = "masks or colour or several_given or edges"
    env = {**os.environ, "ECC_JAX_CPU_LANES": lanes, "JAX_PLATFORMS": "cpu"}
    out = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", __file__, "-k", chosen],
        env=env,
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stdout[-3000:]
    assert " passed" in out.stdout and "skipped" not in out.stdout, out.stdout[-3000:]


@needs_kernel
def test_derivatives_come_from_the_reference():
    """forward_gram's derivative in p and in the template equals the reference's."""
    prob = problem(TEMPLATE, IMAGE)
    m = MOTIONS["homography"]
    p = m.params(jnp.asarray(WARPS["homography"]))
    t, off = (prob.template - 100.0).T[:, None], jnp.array([90.0])

    def loss(f, t, p):
        g = f(prob, t, off, m, p, "linear")
        return jnp.sum(g * jnp.arange(g.size).reshape(g.shape) / g.size)

    actual = jax.grad(lambda t, p: loss(gram.forward_gram, t, p), argnums=(0, 1))(t, p)
    expected = jax.grad(lambda t, p: loss(gram.reference_gram, t, p), argnums=(0, 1))(t, p)
    for a, e in zip(actual, expected, strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(e), rtol=1e-10, atol=1e-10)
    value = on_the_kernel(lambda t, p: loss(gram.forward_gram, t, p), t, p)
    np.testing.assert_allclose(float(value), float(loss(gram.reference_gram, t, p)), rtol=1e-12)


@needs_kernel
def test_correlation_at_matches_the_sampled_correlation():
    prob = problem(TEMPLATE, IMAGE + 1000.0)  # a large mean: the sums must not cancel
    m = MOTIONS["affine"]
    p = m.params(jnp.asarray(WARPS["affine"]))
    rho, n = on_the_kernel(lambda prob, p: gram.correlation_at(prob, m, p, "linear"), prob, p)
    values, valid = prob.sample(m.matrix(p), "linear")
    expected = correlation(prob.template, values[:, : prob.n_channels], valid)
    assert int(n) == int(valid.sum())
    np.testing.assert_allclose(float(rho), float(expected), rtol=1e-12)


@needs_kernel
def test_alignment_is_the_same_without_the_kernel():
    """ECC_JAX_CPU_KERNEL=0 (the pure-JAX path) returns the same warps, to rounding."""
    script = (
        "import jax, numpy as np, ecc_jax as ej;"
        "from skimage import data;"
        "img = data.camera()[::4, ::4].astype(np.float32);"
        "W0 = np.array([[1, 0, 30.6], [0, 1, 40.3], [0, 0, 1]], np.float32);"
        "r = ej.align(img[40:90, 30:90], img, init=W0, motion='homography', max_iters=20);"
        "print(ej.gram.kernel_available(), *np.asarray(r.warp).ravel(), float(r.rho))"
    )
    runs = []
    for flag in ("1", "0"):
        env = {**os.environ, "ECC_JAX_CPU_KERNEL": flag, "JAX_PLATFORMS": "cpu"}
        out = subprocess.run(
            [sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True
        )
        used, *numbers = out.stdout.split()
        runs.append((used, np.array(numbers, float)))
    assert [used for used, _ in runs] == ["True", "False"]
    np.testing.assert_allclose(runs[0][1], runs[1][1], atol=2e-4)
