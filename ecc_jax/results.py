"""The result of an alignment, and its per-pair status codes."""

from __future__ import annotations

import enum

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

__all__ = ["Alignment", "Status", "select"]


class Status(enum.IntEnum):
    """Why an alignment stopped. ``Alignment.status`` holds these as int32 codes.

    Numerical trouble is reported here, per pair, never raised: in a batch, one bad
    pair costs one status code. ``CONVERGED`` and ``MAX_ITERS`` leave a usable warp
    (:meth:`Status.ok`); the others are failures.

    Examples:
        >>> ej.Status(1).name
        'MAX_ITERS'
        >>> int(ej.Status.NO_OVERLAP)
        4
        >>> ej.Status(5).name
        'DIVERGED'
    """

    CONVERGED = 0
    """The stopping rule fired: ``||dp|| < tol``; or the iterate came back within ``tol`` of
    where it was 2, 3 or 4 updates before, each of its last 4 steps under ``100 * tol`` (a
    cycle about a kink of bilinear sampling: :mod:`ecc_jax.loop`); or, with ``rho_tol``,
    ``|delta rho| < rho_tol``. The step below ``tol`` (or closing the cycle) is not applied:
    the warp is the one it started from, where it measured rho."""
    MAX_ITERS = 1
    """``max_iters`` iterations ran without meeting the stopping rule (always so for ``tol=0``)."""
    NONFINITE = 2
    """A NaN or infinity appeared (in the images, the initial warp, or an update)."""
    DEGENERATE = 3
    """No well-defined update: a flat template or warped image, or a singular Hessian."""
    NO_OVERLAP = 4
    """Fewer than N + 2 valid pixels (template warped outside the image, or empty masks)."""
    DIVERGED = 5
    """The warp ran away: relative to where the iterations started, it maps the template
    centre outside the image, changes the template's area more than 4x either way or
    stretches one direction more than 4x another (measured at the template centre).
    A pyramid level that ends so hands its start on to the next (:mod:`ecc_jax.loop`)."""

    @classmethod
    def describe(cls, code) -> str:
        """The status name for an integer code, e.g. ``Status.describe(res.status)``.

        Args:
            code: a Python int, or a NumPy or JAX scalar (int32) code.

        Returns:
            The member's name, a ``str``.

        Examples:
            >>> ej.Status.describe(np.int32(2))
            'NONFINITE'
        """
        return cls(int(code)).name

    @staticmethod
    def ok(code):
        """True where ``code`` is CONVERGED or MAX_ITERS: the warp is a usable result.

        Args:
            code: an int, or a NumPy or JAX array of codes (any shape).

        Returns:
            A bool, or a bool array of the shape of ``code`` (NumPy in, NumPy out;
            JAX in, JAX out).

        Examples:
            >>> ej.Status.ok(np.array([0, 1, 2, 3, 4]))
            array([ True,  True, False, False, False])
        """
        return (code == Status.CONVERGED) | (code == Status.MAX_ITERS)


RUNNING = -1  # internal: the loop is still going


def select(condition, if_true, if_false):
    """The leaves of the pytree ``if_true`` where ``condition``, else ``if_false``'s (two
    pytrees of one structure; ``None`` leaves stay ``None``)."""
    return jax.tree.map(lambda a, b: jnp.where(condition, a, b), if_true, if_false)


class Alignment(eqx.Module):
    """Result of :func:`ecc_jax.align`: a pytree, batched by ``jax.vmap`` like any other.

    Float fields have the images' float dtype (float32, or float64 for float64 inputs
    with ``jax_enable_x64``); under ``jax.vmap`` or :func:`ecc_jax.align_batch` every
    field gains a leading batch axis.

    Attributes:
        warp: (3, 3) matrix mapping template (x, y, 1) to image coordinates (OpenCV's
            ``warpMatrix``; hand ``warp[:2]`` to ``cv2.warpAffine`` with ``WARP_INVERSE_MAP``).
        params: (N,) motion parameters of ``warp`` (see :mod:`ecc_jax.warps`).
        rho: () correlation coefficient at ``warp`` over the valid pixels, of the images
            prefiltered by ``blur_sigma``; NaN where undefined.
        iterations: () number of iterations, each one step computed (int32; at the finest
            level for pyramids). The step that meets ``tol`` (or closes a cycle) is counted
            but not applied: the warp is the one it started from, where it measured rho.
        status: () a :class:`Status` code (int32).
        warps: with ``history=True``, (max_iters + 1, 3, 3): the warp after each
            iteration of the finest level's stage that ``warp`` comes from (see
            ``blur_sigma``), ``warps[0]`` the stage's start; entries after the last
            iteration repeat the final warp. Otherwise None.
        rhos: with ``history=True``, (max_iters + 1,): rho at ``warps[j]`` (of that
            stage's images). Otherwise None.
        level_iterations: (levels,) int32, the iterations of every pyramid level, coarse
            first (the last entry is ``iterations``).
        level_status: (levels,) int32, the status of every level, coarse first (the last
            entry is ``status``).
        level_rho: (levels,) the final rho of every level, coarse first (the last entry
            is ``rho``; rho of a coarse level is that of its subsampled images).
        covariance: (N, N) the covariance of ``params`` due to image noise, estimated
            from the fit itself (:mod:`ecc_jax.uncertainty`: the sandwich of the
            methods' stopping equations at the solution and the residual's noise level,
            noise assumed i.i.d. and equal in the template and the image, both counted).
            Not counted: interpolation bias, a wrong motion or photometric model,
            outliers, and ``method="optimistix"``'s pull towards half-pixel positions. NaN
            where ``status`` is a failure. Not differentiated.
        corner_std: (4,) the standard deviation (px, first order) of the template's
            corners ``(0, 0), (w - 1, 0), (0, h - 1), (w - 1, h - 1)`` mapped by
            ``warp``: the radial ``sqrt(var_x + var_y)`` of each corner, from
            ``covariance``. NaN where it is.
        blur_sigma: () the Gaussian prefilter (px) of the finest level's images whose
            rho ``warp`` maximises: with ``blur_sigma="auto"``, chosen per pair from the
            data (:mod:`ecc_jax.prefilter`: 1 px, or 0 where the unprefiltered images
            agree with that answer).

    Examples:
        >>> from ecc_jax.synthetic import shaky_stack
        >>> (template, image), _ = shaky_stack(2)  # (64, 64) float32: 2 pyramid levels
        >>> res = ej.align(template, image)
        >>> res.warp.shape, res.params.shape, res.level_status.shape
        ((3, 3), (6,), (2,))
        >>> print(ej.Status.describe(res.status), bool(res.rho > 0.99))
        CONVERGED True
    """

    warp: Float[Array, "3 3"]
    params: Float[Array, " N"]
    rho: Float[Array, ""]
    iterations: Int[Array, ""]
    status: Int[Array, ""]
    warps: Float[Array, "J 3 3"] | None = None
    rhos: Float[Array, " J"] | None = None
    level_iterations: Int[Array, " L"] | None = None
    level_status: Int[Array, " L"] | None = None
    level_rho: Float[Array, " L"] | None = None
    covariance: Float[Array, "N N"] | None = None
    corner_std: Float[Array, " 4"] | None = None
    blur_sigma: Float[Array, ""] | None = None

    @property
    def converged(self) -> Bool[Array, ""]:
        """True where ``status == Status.CONVERGED`` (a bool array of ``status``'s shape).

        Examples:
            >>> from ecc_jax.synthetic import shaky_stack
            >>> (template, image), _ = shaky_stack(2)
            >>> bool(ej.align(template, image).converged)
            True
        """
        return self.status == Status.CONVERGED

    @property
    def ok(self) -> Bool[Array, ""]:
        """True where the warp is a usable result: :meth:`Status.ok` of ``status``.

        Examples:
            >>> from ecc_jax.synthetic import shaky_stack
            >>> (template, image), _ = shaky_stack(2)
            >>> flat = ej.align(np.full_like(template, 3.0), image)  # nothing to align
            >>> print(ej.Status.describe(flat.status), bool(flat.ok))
            DEGENERATE False
        """
        return Status.ok(self.status)
