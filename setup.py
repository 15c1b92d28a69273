"""Build the optional compiled CPU kernel (ecc_jax/csrc/gram.cc, an XLA FFI target).

Everything else is in pyproject.toml. The kernel needs a C++17 compiler and the XLA FFI
headers, from ``jax.ffi.include_dir()`` (pyproject.toml puts jax and jaxlib in the build
environment); where it cannot be built, ecc_jax installs without it and uses its pure-JAX
path (``ecc_jax.gram.kernel_available()`` tells which).
"""

import warnings

from setuptools import Extension, setup


def kernel_extensions() -> list[Extension]:
    try:
        import jax.ffi
        import jaxlib.version
    except ImportError as err:
        warnings.warn(f"building ecc_jax without its kernel: {err}", stacklevel=1)
        return []
    return [
        Extension(
            "ecc_jax._gram_cpu",
            sources=["ecc_jax/csrc/gram.cc"],
            include_dirs=[jax.ffi.include_dir()],
            # An older jaxlib cannot run handlers built on newer headers: ecc_jax.gram checks.
            define_macros=[("ECC_JAX_BUILT_WITH_JAXLIB", f'"{jaxlib.version.__version__}"')],
            language="c++",
            # No trapping maths: lets the compiler vectorise the selects and divisions. No
            # contraction into FMA (GCC's default for C++ where FMA is, as in the kernel's
            # x86 paths): the warped points round as the reference's do, so a point on an
            # image edge falls on the same side; the kernel fuses only its sums, explicitly.
            extra_compile_args=["-std=c++17", "-O3", "-fno-trapping-math", "-ffp-contract=off"],
            optional=True,  # a failed build warns and leaves the pure-JAX path
        )
    ]


setup(ext_modules=kernel_extensions())
