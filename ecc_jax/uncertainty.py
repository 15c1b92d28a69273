"""Error bars of an alignment: the covariance of the warp parameters, from the fit itself.

Maximising rho is least squares of the warped image against the template's gain and
bias (the paper's eq. 25): ``i(p) = a t + b 1 + e``. Near the solution, Gauss-Newton
on ``(p, a, b)`` gives the covariance of ``p``

    Sigma_p = sigma^2 (1 + a^2) (G^T P G - sigma^2 N_G)^-1,

where ``G`` (K, N) are the warped image's steepest-descent images (eq. 7) over the valid
pixels, ``P`` projects out the constant and the template (the gain and bias, which are
estimated with ``p``), ``a`` is the fitted gain and ``sigma^2`` the noise variance,
assumed equal and independent on every pixel of both images (the template's noise
enters as ``a^2 sigma^2``). ``sigma^2`` is estimated from the residual ``e``:

    ||e||^2 = ||i_bar||^2 (1 - rho^2),   sigma^2 = ||e||^2 / ((K C - N - 1 - C) (c + a^2)),

over ``K C - N - 1 - C`` degrees of freedom (K valid pixels, C channels, N warp
parameters, one gain, a bias per channel). ``c`` is the mean over the valid pixels of
the sum of the squared interpolation weights (1 on pixel centres, 1/4 midway for
bilinear): interpolation shrinks the image noise's variance in the residual by it, but
not its effect on the warp, which is that of the image's own noise wherever ``G``
varies slowly over a pixel (the interpolation weights sum to 1) -- hence ``1 + a^2``
in ``Sigma_p`` against ``c + a^2`` in the residual.

``G`` is the gradient of the *noisy* image, so ``G^T P G`` also holds the energy of the
noise's gradients; its expectation ``sigma^2 N_G`` (:attr:`FitSums.gradient_noise`) is
taken out, leaving an estimate of the noise-free image's information. (Without it the
error bars of ill-conditioned models, homographies above all, come out 10-35% short in
Monte-Carlo; with it every method and motion measured is within 0.8-1.25x:
benchmarks/RESULTS.md, issue 21.)

What is counted: noise, as the residual shows it. What is not: interpolation bias, a
wrong motion model or photometric model (both inflate the residual and so the estimate,
but their errors are not random), outliers, and noise correlated between pixels.
With ``blur_sigma > 0`` the prefilter correlates the noise; the estimate then divides
the residual by the blur's variance reduction (the sum of its squared weights), takes
no gradient noise out, and is an approximation, not validated by Monte-Carlo.
Everything is computed once at the returned warp on the finest level, by one
:func:`ecc_jax.gram.forward_gram` pass, the same for every method.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .gram import centred_sums, forward_gram
from .methods.base import SpdSolver
from .objective import Problem, build_problem, masked_mean
from .sampling import interpolation_variance
from .warps import Motion, apply_warp

__all__ = [
    "FitSums",
    "corner_covariance",
    "corners",
    "fit_sums",
    "inverse_fisher",
    "noise_variance",
    "problem",
    "warp_covariance",
]


def corners(shape: tuple[int, int], dtype=jnp.float32) -> Float[Array, "4 2"]:
    """The template's corner pixel centres (x, y) in :func:`ecc_jax.corner_error`'s order:
    ``(0, 0), (w - 1, 0), (0, h - 1), (w - 1, h - 1)``."""
    h, w = shape
    return jnp.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], dtype)


def problem(
    template: Float[Array, "Ht Wt C"],
    image: Float[Array, "H W C"],
    template_mask=None,
    image_mask=None,
    *,
    blur_sigma: float = 0.0,
    interpolation: str = "linear",
) -> Problem:
    """The :class:`~ecc_jax.objective.Problem` the estimate needs: the pair prefiltered by
    ``blur_sigma`` (its border trimmed, as the finest level's), with the image's gradients."""
    return build_problem(
        template,
        image,
        template_mask,
        image_mask,
        blur_sigma=blur_sigma,
        interpolation=interpolation,
        image_gradients_needed=True,
        template_gradients_needed=False,
    )


def corner_covariance(
    motion: Motion, p: Float[Array, " N"], covariance: Float[Array, "N N"], shape
) -> Float[Array, "4 2 2"]:
    """First-order covariance (px^2) of the template's four :func:`corners` mapped by
    ``W(p)``, from the parameters' ``covariance``."""
    J = motion.jacobian(p, corners(shape, p.dtype))  # (4, 2, N)
    return jnp.einsum("kan,nm,kbm->kab", J, covariance, J)


class FitSums(NamedTuple):
    """The sums of the fit ``i(p) = a t + b 1 + e`` at one warp (every sum over the valid
    pixels and the channels).

    Attributes:
        fisher: (N, N) ``G^T P G``, the Gauss-Newton Hessian with the gain and bias
            projected out (the Fisher information of ``p`` times the noise variance).
        gain: ``a``, the least-squares gain of the template onto the warped image.
        residual2: ``||e||^2``.
        dof: the residual's degrees of freedom, ``K C - N - 1 - C``.
        weights2: the mean over the valid pixels of the squared interpolation weights'
            sum (:func:`ecc_jax.sampling.interpolation_variance`).
        gradient_noise: (N, N) ``sum_k c_k J_k^T J_k / 2`` over the pixels whose warped
            position lies in the image (``J_k`` = d phi / dp at pixel k, ``c_k`` its
            squared interpolation weights): ``fisher``'s expected share of the image
            noise, per unit noise variance (central differences of unit i.i.d. noise
            have variance 1/2 along each axis).
        defined: every sum is finite, the template is not flat and ``dof > 0``.
    """

    fisher: Float[Array, "N N"]
    gain: Float[Array, ""]
    residual2: Float[Array, ""]
    dof: Float[Array, ""]
    weights2: Float[Array, ""]
    gradient_noise: Float[Array, "N N"]
    defined: Bool[Array, ""]


def fit_sums(
    problem: Problem, motion: Motion, p: Float[Array, " N"], interpolation: str
) -> FitSums:
    """:class:`FitSums` at ``W(p)``, from one :func:`ecc_jax.gram.forward_gram` pass.

    ``problem`` must hold the image's gradients (``image_gradients_needed=True``).
    """
    N, C = motion.n_params, problem.n_channels
    t_offset = masked_mean(problem.template, problem.template_valid)
    i_offset = _image_offset(problem)
    template = (problem.template - t_offset).T  # (C, K)
    points = apply_warp(motion.matrix(p), problem.grid)
    weights2 = interpolation_variance(points, interpolation)
    columns = jnp.stack([template, jnp.broadcast_to(weights2, template.shape)], axis=1)
    # The columns: G (:N), t (N), the squared weights (N + 1), i (N + 2), 1 (N + 3).
    gram = forward_gram(problem, columns, i_offset, motion, p, interpolation, jacobian=True)
    centred, _, n = centred_sums(gram)
    t, i = N, N + 2
    tt, ti, ii = centred[t, t], centred[t, i], centred[i, i]
    safe_tt = jnp.where(tt > 0, tt, 1)
    g_t = centred[:N, t]
    dof = C * n - N - 1 - C
    H, W = problem.image.shape[:2]
    inside = jnp.all((points >= 0) & (points <= jnp.array([W - 1, H - 1], points.dtype)), axis=1)
    share = jnp.where(inside & problem.template_valid, weights2, 0) * C / 2
    J = motion.jacobian(p, problem.grid)  # (K, 2, N)
    return FitSums(
        fisher=centred[:N, :N] - jnp.outer(g_t, g_t) / safe_tt,
        gain=ti / safe_tt,
        residual2=jnp.maximum(ii - ti * ti / safe_tt, 0),
        dof=dof,
        weights2=gram[0, N + 1, N + 3] / jnp.maximum(n, 1),
        gradient_noise=jnp.einsum("k,kan,kam->nm", share, J, J),
        defined=(tt > 0) & (dof > 0) & jnp.all(jnp.isfinite(gram)),
    )


def _image_offset(problem: Problem) -> Float[Array, " C"]:
    """An offset near the warped image's mean, for exact one-pass sums: the mean of every
    fourth row and column of the image's valid pixels (no gradient; 0 if none)."""
    image = problem.image[::4, ::4]
    C = image.shape[-1]
    if problem.image_valid is None:
        valid = jnp.ones(image.shape[0] * image.shape[1], bool)
    else:
        valid = problem.image_valid[::4, ::4].ravel()
    return jax.lax.stop_gradient(masked_mean(image.reshape(-1, C), valid))


def noise_variance(sums: FitSums, blur_sigma: float = 0.0) -> Float[Array, ""]:
    """The module docstring's ``sigma^2``, each image's noise variance (grey levels^2),
    from the residual; ``blur_sigma`` is the prefilter's (0 for none)."""
    weights2 = sums.weights2 if blur_sigma <= 0 else 1.0  # blurred noise is smooth over a pixel
    spread = _blur_variance(blur_sigma) * (weights2 + sums.gain**2)
    return sums.residual2 / (jnp.maximum(sums.dof, 1) * spread)


def inverse_fisher(
    sums: FitSums, noise: Float[Array, ""] | float = 0.0
) -> tuple[Float[Array, "N N"], Bool[Array, ""]]:
    """``(G^T P G - noise * gradient_noise)^-1`` (symmetric), and whether it is defined
    (``sums.defined`` and not singular to working precision). Where taking out the
    gradients' noise would leave a matrix that is not positive definite (noise swamping
    the texture), it is not taken out."""
    N = sums.fisher.shape[0]
    clean = SpdSolver.of(sums.fisher - noise * sums.gradient_noise)
    solver = jax.tree.map(lambda a, b: jnp.where(clean.ok, a, b), clean, SpdSolver.of(sums.fisher))
    inverse = jax.vmap(solver.solve)(jnp.eye(N, dtype=sums.fisher.dtype))
    inverse = (inverse + inverse.T) / 2
    return inverse, sums.defined & solver.ok & jnp.all(jnp.isfinite(inverse))


def warp_covariance(
    problem: Problem,
    motion: Motion,
    p: Float[Array, " N"],
    interpolation: str,
    blur_sigma: float = 0.0,
) -> tuple[Float[Array, "N N"], Bool[Array, ""]]:
    """The module docstring's ``Sigma_p`` at ``W(p)``, and whether it is defined.

    ``problem`` must hold the image's gradients (``image_gradients_needed=True``) and be
    prefiltered by ``blur_sigma``. Not defined (False, the matrix then meaningless) where
    the sums are not finite, too few pixels are valid, the template is flat or
    ``G^T P G`` is singular.
    """
    sums = fit_sums(problem, motion, p, interpolation)
    sigma2 = noise_variance(sums, blur_sigma)
    inverse, defined = inverse_fisher(sums, sigma2 if blur_sigma <= 0 else 0.0)
    covariance = sigma2 * (1 + sums.gain**2) * inverse
    return covariance, defined & jnp.all(jnp.isfinite(covariance))


def _blur_variance(blur_sigma: float) -> float:
    """The variance of i.i.d. unit noise after the Gaussian prefilter of
    :func:`ecc_jax.gaussian_blur`: the sum of its 2-D kernel's squared weights (1 without)."""
    radius = int(4.0 * blur_sigma + 0.5)
    if radius == 0:
        return 1.0
    kernel = np.exp(-0.5 * (np.arange(-radius, radius + 1) / blur_sigma) ** 2)
    return float(np.sum((kernel / kernel.sum()) ** 2)) ** 2
