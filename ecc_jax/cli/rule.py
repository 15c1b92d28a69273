"""The success rule of the ``ecc-jax`` commands, :func:`verdict`: the same for ``align``,
``demo`` and every frame of ``stack``; a failure exits 1. An alignment succeeds when

* its status is CONVERGED, or MAX_ITERS with rho >= ``RHO_MIN`` = 0.5 (below it, the
  aligned image, after the best gain and bias, explains less than a quarter of the
  template's variance); NONFINITE, DEGENERATE, NO_OVERLAP and DIVERGED fail; and
* its warp is plausible: the template centre maps inside the image, and the warp's local
  affine part there (the Jacobian of the homography), relative to the start warp's,
  does not mirror the template, changes the area by a factor within [1/4, 4]
  (``MAX_AREA_CHANGE``) and stretches no direction more than 4 times another
  (``MAX_STRETCH``); for MAX_ITERS, an answer still moving, within 1.5x
  (``UNCONVERGED_SHAPE_LIMIT``) for both.

The thresholds come from measurements (affine fa-ecc, 50 iterations, 95 pairs from
``skimage.data``: camera, moon, astronaut's channels against each other, textures, with
noise of up to 4.6 times the image's standard deviation; 200 px crops of the 512 px camera
with and without the search; shifts beyond the capture range; unrelated images). The 46
correct alignments (corner error < 1 px; 13 of them MAX_ITERS) had rho >= 0.53, area
changes 0.99-1.01 and stretch <= 1.05: the rule fails none of them. Of the 35 gross
failures (33 MAX_ITERS, rho -0.08 to 0.79, area changes 0.08 to 1231) it fails 22; the 13
it passes had rho 0.51-0.79, area changes 0.50-3.0 and stretch <= 3.8 (shifts of 20-90 px
between same-size images, and crops not searched). So a MAX_ITERS that passes is not proven
right: the rule rejects what rho or the warp's shape shows to be wrong, and is loose on
purpose, since a failure exits 1 and writes no aligned image. Near misses (1-4 px under
extreme noise) fail on rho in 6 of 14. The correct MAX_ITERS answers all kept their start's
shape within 1.05x, so an unconverged warp is held to 1.5x: a crop of camera aligned from the
identity without the search ends MAX_ITERS at rho 0.66, 57 degrees off, area 1.34x and
stretch 2.35x, which the 4x limits pass.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

import ecc_jax as ej
from ecc_jax.loop import MAX_AREA_CHANGE, MAX_STRETCH, footprint, footprint_checks

__all__ = ["RHO_MIN", "SUCCESS_RULE", "implausible", "verdict"]

RHO_MIN = 0.5  # MAX_ITERS below this fails the success rule (see the module docstring)
UNCONVERGED_SHAPE_LIMIT = 1.5  # MAX_ITERS: area change and stretch at most this
STATUS_REASONS = {
    ej.Status.NONFINITE: "a NaN or infinity appeared (status NONFINITE): check the images and "
    "the initial warp",
    ej.Status.DEGENERATE: "no well-defined update (status DEGENERATE): the template or the "
    "warped image is flat, or its texture cannot fix the motion",
    ej.Status.NO_OVERLAP: "the warped template left the image (status NO_OVERLAP)",
    ej.Status.DIVERGED: "the warp ran away (status DIVERGED): it maps the template centre "
    "outside the image, or changes its area or shape more than 4x",
}
SUCCESS_RULE = (
    f"An alignment succeeds when its status is CONVERGED, or MAX_ITERS with rho >= {RHO_MIN}, "
    "and its warp is plausible: the template centre maps inside the image, and, relative to "
    f"the start warp, the area changes by at most {MAX_AREA_CHANGE:g}x either way and no "
    f"direction is stretched more than {MAX_STRETCH:g}x another ({UNCONVERGED_SHAPE_LIMIT:g}x "
    "for MAX_ITERS). "
)


def verdict(result, template_shape, image_shape, init=None) -> tuple[bool, str]:
    """The CLI's success rule (module docstring): whether an alignment succeeded, and why not.

    Args:
        result: anything with ``status`` (an :class:`ecc_jax.Status` code), ``rho``,
            ``iterations`` and ``warp`` (3, 3): an :class:`ecc_jax.Alignment`, or one frame
            of an :class:`ecc_jax.StackAlignment`.
        template_shape: (H, W) of the template, in pixels.
        image_shape: (H, W) of the image, in pixels.
        init: the start warp (3, 3), or None for the identity (also for ``"search"``: a
            translation); the warp's change of area and stretch is measured from it.

    Returns:
        ``(ok, reason)``: reason is ``""`` for a success, else a sentence saying why it failed.
    """
    status = ej.Status(int(result.status))
    if not ej.Status.ok(status):
        return False, STATUS_REASONS[status]
    rho = float(result.rho)
    if status == ej.Status.CONVERGED:
        stopped = "converged"
    else:
        stopped = f"did not converge in {int(result.iterations)} iterations"
        if not rho >= RHO_MIN:
            return False, f"{stopped} and rho {rho:.3g} < {RHO_MIN}: the images may not overlap"
    limit = None if status == ej.Status.CONVERGED else UNCONVERGED_SHAPE_LIMIT
    problem = implausible(result.warp, template_shape, image_shape, init, limit)
    return (False, f"{stopped} (rho {rho:.3g}) but {problem}") if problem else (True, "")


def implausible(warp, template_shape, image_shape, init=None, limit=None) -> str:
    """Why ``warp`` (3, 3, template -> image) is not a plausible alignment, or ``""``: the
    library's runaway rule (status DIVERGED, :func:`ecc_jax.loop.ran_away`), measured here
    from ``init`` (None: the identity) rather than from the finest level's start; ``limit``,
    where given, tightens both the area and the stretch limit to it.
    """
    max_area = MAX_AREA_CHANGE if limit is None else min(limit, MAX_AREA_CHANGE)
    max_stretch = MAX_STRETCH if limit is None else min(limit, MAX_STRETCH)
    h, w = template_shape
    start = np.eye(3) if init is None else np.asarray(init, np.float64)
    # as JAX arrays of its default float (float64 only under x64, without a warning)
    found = footprint(jnp.asarray(warp), jnp.asarray(start), ((w - 1) / 2, (h - 1) / 2))
    if not bool(found.finite):
        return "the warp sends the template centre to infinity"
    inside, area_ok, stretch_ok = footprint_checks(found, image_shape, max_area, max_stretch)
    x, y = (float(v) for v in found.point)
    height, width = image_shape
    if not bool(inside):
        return (
            f"the warp maps the template centre to ({x:.1f}, {y:.1f}), outside the "
            f"{width}x{height} image"
        )
    area, stretch = float(found.area), float(found.stretch)
    if area < 0:
        return f"the warp mirrors the template (its area's factor is {area:.3g})"
    if not bool(area_ok):
        return (
            f"the warp changes the template's area by a factor of {area:.3g} (a plausible "
            f"one: 1/{max_area:g} to {max_area:g})"
        )
    if not bool(stretch_ok):
        return (
            f"the warp stretches one direction {stretch:.3g} times more than another (a "
            f"plausible one: at most {max_stretch:g})"
        )
    return ""
