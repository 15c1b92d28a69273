"""Build the optional compiled CPU kernel (ecc_jax/csrc/gram.cc, an XLA FFI target).

Everything else is in pyproject.toml. The kernel needs a C++17 compiler and the XLA FFI
headers that jaxlib ships; where it cannot be built, ecc_jax installs without it and
uses its pure-JAX path (``ecc_jax.gram.kernel_available()`` tells which).
"""

from pathlib import Path

import jaxlib
from setuptools import Extension, setup

FFI_HEADERS = str(Path(jaxlib.__file__).parent / "include")

setup(
    ext_modules=[
        Extension(
            "ecc_jax._gram_cpu",
            sources=["ecc_jax/csrc/gram.cc"],
            include_dirs=[FFI_HEADERS],
            language="c++",
            extra_compile_args=["-std=c++17", "-O3", "-fno-trapping-math"],
            optional=True,
        )
    ]
)
