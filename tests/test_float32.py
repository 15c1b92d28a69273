"""float32: explicit float32 inputs stay float32 end to end and still align accurately.

(tests/conftest.py enables x64 globally, so these tests pass float32 arrays explicitly.)
"""

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import OFFSET, SHAPE, make_pair

import ecc_jax as ej


# Each method and each of these motions at least once, the homography (whose projective
# terms, ~1e-4, are the hardest on float32) with both; each case compiles its own program.
@pytest.mark.parametrize(
    ("method", "motion"),
    [
        ("fa-ecc", "euclidean"),
        pytest.param("fa-ecc", "homography", marks=pytest.mark.slow),
        pytest.param("ic-ecc", "affine", marks=pytest.mark.slow),
        ("ic-ecc", "homography"),
    ],
)
def test_float32_alignment_is_float32_and_accurate(method, motion):
    template, image, W = make_pair(motion, gain=0.7, bias=30.0)
    res = ej.align(
        template.astype(np.float32),
        image.astype(np.float32),
        motion=motion,
        method=method,
        init=OFFSET.astype(np.float32),
        max_iters=40,
    )
    assert res.warp.dtype == jnp.float32 and res.rho.dtype == jnp.float32
    assert res.status in (ej.Status.CONVERGED, ej.Status.MAX_ITERS)
    assert ej.corner_error(res.warp, W, SHAPE) < 0.02


def test_float32_sampling_and_ecc():
    template, image, W = make_pair("affine")
    t32, i32 = template.astype(np.float32), image.astype(np.float32)
    warped = ej.warp_image(i32, W.astype(np.float32), (64, 64))
    assert warped.dtype == jnp.float32
    np.testing.assert_allclose(warped, ej.warp_image(image, W, (64, 64)), atol=2e-3)
    rho32 = ej.ecc(t32, i32, W.astype(np.float32))
    assert rho32.dtype == jnp.float32
    np.testing.assert_allclose(rho32, ej.ecc(template, image, W), atol=1e-5)
