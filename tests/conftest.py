"""Test set-up: float64 for the numerics (set once, globally), shared real images, and one
compilation cache for the run.

float32 tests pass explicit float32 inputs (see tests/test_float32.py).
Heavy cases are marked ``@pytest.mark.slow`` and run only with ``--runslow``.

The cache: most of the suite's time is XLA compiling the same few alignment programs again,
in each xdist worker and in each module (:func:`_free_compiled_programs` drops them). JAX's
persistent cache, in a directory made for this run and shared by its workers, compiles each
once (a default ``ej.align`` compiled again: 47 s, loaded: 5-15 s, on a loaded 2-core
machine). The directory is removed at the end of the run: nothing outlives it.
"""

import gc
import os
import shutil
import tempfile

import jax

jax.config.update("jax_enable_x64", True)
os.environ.setdefault("ECC_JAX_NO_CACHE", "1")  # hermetic: the CLI does not write a disk cache

_CACHE_VARIABLE = "ECC_JAX_TEST_COMPILATION_CACHE"  # inherited by the xdist workers
_OWNS_CACHE = _CACHE_VARIABLE not in os.environ
if _OWNS_CACHE:
    os.environ[_CACHE_VARIABLE] = tempfile.mkdtemp(prefix="ecc_jax-tests-")
jax.config.update("jax_compilation_cache_dir", os.environ[_CACHE_VARIABLE])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from skimage import data  # noqa: E402


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="run slow tests")


def pytest_unconfigure(config):
    if _OWNS_CACHE:
        shutil.rmtree(os.environ[_CACHE_VARIABLE], ignore_errors=True)


def pytest_collection_modifyitems(config, items):
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="slow: needs --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drop every compiled program after each test module.

    Each compiled alignment maps a few hundred code regions; one process running the whole
    suite would pass Linux's default ``vm.max_map_count`` (65530) and die inside XLA's
    compiler (a segfault or abort, at whichever test crosses it).
    """
    yield
    jax.clear_caches()
    gc.collect()


REAL_IMAGES = ("camera", "astronaut", "coins", "moon", "brick", "text", "coffee", "grass")


def real_image(name: str, size: int = 96, offset: int = 0) -> np.ndarray:
    """A float64 grey crop (size, size) of a ``skimage.data`` image, 0..255."""
    img = getattr(data, name)()
    if img.ndim == 3:
        img = img[..., :3] @ np.array([0.299, 0.587, 0.114])
    img = img.astype(np.float64)
    if img.max() <= 1.0:
        img = img * 255.0
    h, w = img.shape
    y0 = min(max((h - size) // 2 + offset, 0), h - size)
    x0 = min(max((w - size) // 2 + offset, 0), w - size)
    return np.ascontiguousarray(img[y0 : y0 + size, x0 : x0 + size])


@pytest.fixture(scope="session")
def camera():
    return real_image("camera", 128)
