"""The forward steps' pass over the template: every sum of a step from one Gram matrix.

:func:`forward_gram` returns, per channel ``c``, the Gram matrix (M, M) of the pixel
columns

    [G_c (N columns), a_c (P columns), i_c - offset_c, 1],    M = N + P + 2,

summed over the valid pixels (the sample's validity and the template's): ``i_c`` is the
image sampled at ``W(p) x``, ``G_c = grad i_c . d W(p) x / dp`` its steepest-descent
images (eq. 7), ``a_c`` given columns: the template for the forward steps (P = 1),
the template's steepest-descent images and the template for the inverse ones
(P = N + 1, no ``G``). With ``a = t`` alone it is the 3 x 3 matrix of
``[t, i - offset, 1]``, which :func:`correlation_at` turns into rho.

One contract, two implementations:

* :func:`reference_gram`, pure JAX: the problem's packed source sampled by
  :func:`ecc_jax.sampling.sample_planes`, :meth:`Motion.steepest_descent`, one einsum.
  Any platform, any interpolation; the derivatives of :func:`forward_gram` are its own.
* a compiled CPU kernel (``csrc/gram.cc``, an XLA FFI target): bilinear, float32 or
  float64. It reads the masked image (``Problem.image``, channels last) itself and
  takes the gradients from its taps (no gradient planes), the Jacobian from ``d W / dp``
  (any motion model), and sums each pixel's columns as it goes, in double precision,
  split over XLA's CPU threads. Its vector code takes AVX-512 or AVX2 where the CPU has
  them (chosen at run time) and portable vectors elsewhere.

:func:`forward_gram` uses the kernel on the CPU where it is built and applies (one
``lax.platform_dependent`` per call, so the same program runs unchanged on an
accelerator); set ``ECC_JAX_CPU_KERNEL=0`` to always use the reference, and
``ECC_JAX_CPU_LANES=avx2`` or ``portable`` to run the kernel's narrower vector code (its
tests do).
"""

from __future__ import annotations

import ctypes
import importlib.util
import os
import re
from functools import partial

import jax
import jax.numpy as jnp
import jaxlib.version
from jaxtyping import Array, Bool, Float, Int

from .objective import Problem, correlation, correlation_of_sums, masked_mean
from .warps import Motion

__all__ = [
    "centred_sums",
    "correlation_at",
    "forward_gram",
    "kernel_available",
    "kernel_missing_reason",
    "reference_gram",
]

_TARGETS = {
    jnp.dtype("float32"): "ecc_jax_forward_gram_f32",
    jnp.dtype("float64"): "ecc_jax_forward_gram_f64",
}


def _load_kernel() -> str | None:
    """Register the compiled kernel with XLA; None when it loads, else why not."""
    if os.environ.get("ECC_JAX_CPU_KERNEL", "1") == "0":
        return "disabled by ECC_JAX_CPU_KERNEL=0"
    spec = importlib.util.find_spec("ecc_jax._gram_cpu")
    if spec is None or spec.origin is None:
        return "ecc_jax._gram_cpu is not built"
    try:
        library = ctypes.cdll.LoadLibrary(spec.origin)
        built_with = library.ecc_jax_built_with_jaxlib
        built_with.restype = ctypes.c_char_p
        too_new = _too_new(built_with().decode())
        if too_new:
            return too_new
        for name in _TARGETS.values():
            capsule = jax.ffi.pycapsule(getattr(library, name))
            jax.ffi.register_ffi_target(name, capsule, platform="cpu")
    except (OSError, AttributeError) as err:
        return f"{spec.origin} did not load: {err}"
    return None


def _too_new(built_with: str) -> str | None:
    """Why a kernel built with jaxlib ``built_with`` cannot run here (None if it can)."""

    def release(version: str) -> tuple[int, ...]:
        return tuple(int(part) for part in re.findall(r"\d+", version)[:3])

    running = jaxlib.version.__version__
    if release(running) >= release(built_with):
        return None
    return (
        f"ecc_jax._gram_cpu was built with jaxlib {built_with}, newer than the running "
        f"{running}; rebuild it here: pip install --no-build-isolation -e ."
    )


_KERNEL_MISSING = _load_kernel()


def kernel_available() -> bool:
    """Whether the compiled CPU kernel is in use (see the module docstring).

    Examples:
        >>> ej.gram.kernel_available() == (ej.gram.kernel_missing_reason() is None)
        True
    """
    return _KERNEL_MISSING is None


def kernel_missing_reason() -> str | None:
    """Why the compiled CPU kernel is not in use (None when it is).

    Examples:
        >>> reason = ej.gram.kernel_missing_reason()  # e.g. 'disabled by ECC_JAX_CPU_KERNEL=0'
        >>> reason is None or isinstance(reason, str)
        True
    """
    return _KERNEL_MISSING


def _uses_kernel(problem: Problem, interpolation: str) -> bool:
    return kernel_available() and interpolation == "linear" and problem.image.dtype in _TARGETS


# ----------------------------------------------------------------------------- the contract
def forward_gram(
    problem: Problem,
    columns: Float[Array, "C P K"],
    offset: Float[Array, " C"],
    motion: Motion,
    p: Float[Array, " N"],
    interpolation: str,
    jacobian: bool = True,
    active: Bool[Array, ""] | bool = True,
) -> Float[Array, "C M M"]:
    """The Gram matrices of the module docstring, (C, M, M) with M = N + P + 2.

    Args:
        problem: the pair (its image, validity and grid).
        columns: (C, P, K) the given columns ``a`` (e.g. the template minus an offset).
        offset: (C,) subtracted from the warped image's values.
        motion: the :class:`~ecc_jax.Motion` of ``p``.
        p: (N,) the parameters of the warp ``W(p)``.
        interpolation: ``"linear"`` or ``"cubic"``.
        jacobian: False leaves out the N columns ``G`` (M = P + 2).
        active: False when the result is not needed (a stopped pair of a ``vmap``):
            the kernel then skips the pair's pixels, and the result is meaningless.
            Derivatives are those of the active result.

    Returns:
        (C, M, M) the Gram matrices, in the problem's float dtype (the kernel sums in
        float64). ``gram[c, -1, -1]`` is the number of valid pixels.

    Examples:
        >>> from ecc_jax.objective import build_problem
        >>> from skimage import data
        >>> t = data.camera()[200:216, 200:216, None].astype(np.float32)  # (16, 16, 1)
        >>> problem = build_problem(
        ...     t, t, None, None, blur_sigma=0.0, interpolation="linear",
        ...     image_gradients_needed=True, template_gradients_needed=False)
        >>> motion = ej.get_motion("translation")
        >>> p = motion.identity_params()
        >>> columns = problem.template.T[:, None]  # (C, P, K) = (1, 1, 256): a = t
        >>> gram = ej.gram.forward_gram(problem, columns, jnp.zeros(1), motion, p, "linear")
        >>> gram.shape  # M = N + P + 2 = 2 + 1 + 2
        (1, 5, 5)
        >>> print(int(gram[0, -1, -1]))  # valid pixels
        256
        >>> bool(jnp.allclose(gram[0, 2, 3], gram[0, 2, 2]))  # t . i = t . t at W = I
        True
    """
    if not _uses_kernel(problem, interpolation):
        return reference_gram(problem, columns, offset, motion, p, interpolation, jacobian)
    return _dispatched_gram(
        problem, columns, offset, motion, p, interpolation, jacobian, jnp.asarray(active)
    )


def reference_gram(problem, columns, offset, motion, p, interpolation, jacobian=True):
    """:func:`forward_gram` in pure JAX (same arguments and result, without ``active``).

    Args:
        problem: the pair (its packed source, validity and grid).
        columns: (C, P, K) the given columns.
        offset: (C,) subtracted from the warped image's values.
        motion: the :class:`~ecc_jax.Motion` of ``p``.
        p: (N,) the parameters of the warp.
        interpolation: ``"linear"`` or ``"cubic"``.
        jacobian: False leaves out the G columns.

    Returns:
        (C, M, M) the Gram matrices.

    Examples:
        >>> from ecc_jax.objective import build_problem
        >>> from skimage import data
        >>> t = data.camera()[200:216, 200:216, None].astype(np.float32)  # (16, 16, 1)
        >>> problem = build_problem(
        ...     t, t, None, None, blur_sigma=0.0, interpolation="linear",
        ...     image_gradients_needed=True, template_gradients_needed=False)
        >>> motion = ej.get_motion("translation")
        >>> p = motion.identity_params()
        >>> columns = problem.template.T[:, None]  # (C, P, K) = (1, 1, 256): a = t
        >>> gram = ej.gram.forward_gram(problem, columns, jnp.zeros(1), motion, p, "linear")
        >>> ref = ej.gram.reference_gram(problem, columns, jnp.zeros(1), motion, p, "linear")
        >>> bool(jnp.allclose(ref, gram, rtol=1e-4))
        True
    """
    C = problem.n_channels
    values, valid = problem.sample_planes(motion.matrix(p), interpolation)
    warped = values[:C]
    G = []
    if jacobian:
        steepest = motion.steepest_descent(p, problem.grid, values[C : 2 * C], values[2 * C :])
        G = [steepest[:, n] for n in range(motion.n_params)]  # (C, K) each, eq. (7)
    given = [columns[:, j] for j in range(columns.shape[1])]
    # Pixel-major columns (C, K, M), built in place: the fastest layout for the product.
    every = jnp.stack(G + given + [warped - offset[:, None], jnp.ones_like(warped)], axis=-1)
    every = jnp.where(valid[:, None], every, 0)
    return jnp.einsum("cka,ckb->cab", every, every)


def _reference_of(motion: Motion, interpolation: str, jacobian: bool):
    """:func:`reference_gram` as a function of its array arguments alone (and ``active``,
    which it does not need)."""

    def reference(problem, columns, offset, p, active=True):
        return reference_gram(problem, columns, offset, motion, p, interpolation, jacobian)

    return reference


@partial(jax.custom_jvp, nondiff_argnums=(3, 5, 6))
def _dispatched_gram(problem, columns, offset, motion, p, interpolation, jacobian, active):
    """The kernel on the CPU, the reference elsewhere; derivatives from the reference."""
    kernel = partial(_kernel_gram, motion=motion, jacobian=jacobian)
    reference = _reference_of(motion, interpolation, jacobian)
    return jax.lax.platform_dependent(
        problem, columns, offset, p, active, cpu=kernel, default=reference
    )


@_dispatched_gram.defjvp
def _dispatched_gram_jvp(motion, interpolation, jacobian, primals, tangents):
    # Differentiated, the reference runs for every pair (``active`` drops out): smooth.
    reference = _reference_of(motion, interpolation, jacobian)
    return jax.jvp(reference, primals[:4], tangents[:4])


def _kernel_gram(problem: Problem, columns, offset, p, active, *, motion: Motion, jacobian: bool):
    """:func:`forward_gram` by the compiled kernel (bilinear; any batch dimensions)."""
    dtype = problem.image.dtype
    W = motion.matrix(p).astype(dtype)
    if jacobian:
        dW = jnp.moveaxis(jax.jacfwd(motion.matrix)(p), -1, 0).astype(dtype)  # (N, 3, 3)
    else:
        dW = jnp.zeros((0, 3, 3), dtype)
    C, M = problem.n_channels, dW.shape[0] + columns.shape[-2] + 2
    call = jax.ffi.ffi_call(
        _TARGETS[dtype], jax.ShapeDtypeStruct((C, M, M), dtype), vmap_method="expand_dims"
    )
    return call(
        problem.image,
        jnp.zeros((0, 0), bool) if problem.image_valid is None else problem.image_valid,
        problem.grid,
        columns.astype(dtype),
        problem.template_valid & active,  # no valid pixel: the kernel's work is skipped
        W,
        dW,
        offset.astype(dtype),
    )


def centred_sums(gram: Float[Array, "C M M"]):
    """The sums about the valid pixels' own means, from :func:`forward_gram`'s matrices.

    Returns ``(centred, raw, n)``: ``centred`` (M - 1, M - 1) the products of the columns
    but the last, each centred per channel and summed over the channels; ``raw`` the
    same uncentred (about the offsets); ``n`` the number of valid pixels.

    Args:
        gram: (C, M, M) Gram matrices of :func:`forward_gram` (last column all ones).

    Returns:
        ``(centred, raw, n)``: (M - 1, M - 1), (M - 1, M - 1) and a scalar.

    Examples:
        >>> from ecc_jax.objective import build_problem
        >>> from skimage import data
        >>> t = data.camera()[200:216, 200:216, None].astype(np.float32)  # (16, 16, 1)
        >>> problem = build_problem(
        ...     t, t, None, None, blur_sigma=0.0, interpolation="linear",
        ...     image_gradients_needed=True, template_gradients_needed=False)
        >>> motion = ej.get_motion("translation")
        >>> p = motion.identity_params()
        >>> columns = problem.template.T[:, None]  # (C, P, K) = (1, 1, 256): a = t
        >>> gram = ej.gram.forward_gram(problem, columns, jnp.zeros(1), motion, p, "linear")
        >>> centred, raw, n = ej.gram.centred_sums(gram)
        >>> centred.shape, int(n)
        ((4, 4), 256)
        >>> bool(jnp.allclose(centred[2, 2], ((t - t.mean()) ** 2).sum(), rtol=1e-4))
        True
    """
    n, totals = gram[0, -1, -1], gram[:, -1, :-1]
    raw = gram[:, :-1, :-1].sum(axis=0)
    return raw - jnp.einsum("ca,cb->ab", totals, totals) / jnp.maximum(n, 1), raw, n


# ----------------------------------------------------------------------------- rho
def correlation_at(
    problem: Problem,
    motion: Motion,
    p: Float[Array, " N"],
    interpolation: str,
    offset: Float[Array, " C"] | None = None,
) -> tuple[Float[Array, ""], Int[Array, ""]]:
    """rho of eq. (4) at ``W(p)`` (NaN where undefined) and the number of valid pixels.

    With the kernel, from Gram passes summing the warped image about an offset near its
    mean, so the one-pass sums lose next to nothing to cancellation: ``offset`` where
    given (e.g. the image's mean: one pass), else the warped image's mean a
    first pass finds (two). Without the kernel, from one sampling.

    Args:
        problem: the pair.
        motion: the :class:`~ecc_jax.Motion` of ``p``.
        p: (N,) the parameters of the warp.
        interpolation: ``"linear"`` or ``"cubic"``.
        offset: optional (C,) offset of the warped image's values (no gradient).

    Returns:
        ``(rho, n)``: rho, a scalar in the problem's float dtype, and the number of
        valid pixels (int32).

    Examples:
        >>> from ecc_jax.objective import build_problem
        >>> from skimage import data
        >>> t = data.camera()[200:216, 200:216, None].astype(np.float32)  # (16, 16, 1)
        >>> problem = build_problem(
        ...     t, t, None, None, blur_sigma=0.0, interpolation="linear",
        ...     image_gradients_needed=True, template_gradients_needed=False)
        >>> motion = ej.get_motion("translation")
        >>> p = motion.identity_params()
        >>> rho, n = ej.gram.correlation_at(problem, motion, p, "linear")
        >>> print(round(float(rho), 4), int(n))
        1.0 256
    """
    if not _uses_kernel(problem, interpolation):
        return _sampled_correlation(problem, p, offset, motion=motion, interpolation=interpolation)
    return jax.lax.platform_dependent(
        problem,
        p,
        offset,
        cpu=partial(_gram_correlation, motion=motion),
        default=partial(_sampled_correlation, motion=motion, interpolation=interpolation),
    )


def _sampled_correlation(problem: Problem, p, offset, *, motion: Motion, interpolation: str):
    values, valid = problem.sample(motion.matrix(p), interpolation)
    rho = correlation(problem.template, values[:, : problem.n_channels], valid)
    return rho, valid.sum(dtype=jnp.int32)


def _gram_correlation(problem: Problem, p, offset, *, motion: Motion):
    C = problem.n_channels
    t = (problem.template - masked_mean(problem.template, problem.template_valid)).T[:, None]

    def gram(offset):
        return _dispatched_gram(problem, t, offset, motion, p, "linear", False, jnp.asarray(True))

    if offset is None:
        first = gram(jnp.zeros((C,), t.dtype))
        offset = first[:, 2, 1] / jnp.maximum(first[0, 2, 2], 1)
    sums = gram(jax.lax.stop_gradient(offset).astype(t.dtype))
    centred, _, n = centred_sums(sums)
    rho = correlation_of_sums(centred[0, 1], centred[0, 0], centred[1, 1])
    return rho, jnp.round(n).astype(jnp.int32)
