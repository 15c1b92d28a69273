"""Shared test helpers: a real template/image pair with a known warp.

``make_pair`` cuts a 64x64 template out of a 128x128 crop of a ``skimage.data`` image at
``true_warp(motion)`` = ``OFFSET @ TRUE[motion]``; alignments start at ``OFFSET``. Accuracy
is measured with the library's ``ej.corner_error(warp_a, warp_b, shape)``.
"""

import itertools

import numpy as np
import pytest
from conftest import real_image

import ecc_jax as ej

OFFSET = np.array([[1.0, 0, 30.0], [0, 1.0, 28.0], [0, 0, 1.0]])  # template sits inside the image
TRUE = {
    "translation": [[1, 0, 1.3], [0, 1, -0.8], [0, 0, 1]],
    "euclidean": [
        [np.cos(0.03), -np.sin(0.03), 1.1],
        [np.sin(0.03), np.cos(0.03), -0.6],
        [0, 0, 1],
    ],
    "similarity": [[1.02, -0.03, 0.9], [0.03, 1.02, 0.7], [0, 0, 1]],
    "affine": [[1.03, 0.02, 1.2], [-0.025, 0.98, -0.9], [0, 0, 1]],
    "homography": [[1.02, 0.02, 0.8], [-0.01, 0.99, -1.1], [2e-4, -1e-4, 1]],
}
SIZE = 64  # make_pair's default template side
SHAPE = (SIZE, SIZE)


def true_warp(motion):
    return OFFSET @ np.asarray(TRUE[motion], dtype=float)


def make_pair(motion="affine", name="camera", size=SIZE, gain=1.0, bias=0.0, noise=0.0, seed=0):
    """(template, image, true warp): the template is the image sampled at the true warp."""
    image = real_image(name, 128)
    W = true_warp(motion)
    template = np.asarray(ej.warp_image(image, W, (size, size))) * gain + bias
    template = template + noise * np.random.default_rng(seed).standard_normal(template.shape)
    return template, image, W


def slow_except(keep, cases):
    """``cases`` as pytest parameters, every one not in ``keep`` marked slow: the default run
    keeps the representatives (a tuple case fills several argument names)."""

    def param(case):
        values = case if isinstance(case, tuple) else (case,)
        return case if case in keep else pytest.param(*values, marks=pytest.mark.slow)

    return [param(case) for case in cases]


def latin_square(rows, columns):
    """Every (row, column) pair of two lists of one length as pytest parameters, those off a
    cyclic diagonal marked slow: the default run still sees each row and each column once."""
    n = len(rows)
    if len(columns) != n:
        raise ValueError(f"rows and columns differ in length: {n} and {len(columns)}")
    diagonal = {(rows[i], columns[(i + 3) % n]) for i in range(n)}
    return slow_except(diagonal, list(itertools.product(rows, columns)))
