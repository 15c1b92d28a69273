"""The ``ecc-jax`` command line.

Commands::

    ecc-jax --version
    ecc-jax demo [--out demo.png] [--seed N]
        Align a known affine warp of ``skimage.data.camera()`` (with a gain/bias change
        and noise), print the true and recovered warps, and write a 5-panel picture:
        template | image | aligned | |difference| before | |difference| after, each
        difference taken after the least-squares gain and bias fit of that panel's image
        to the template (so re-lighting is not shown as residual).
    ecc-jax align TEMPLATE IMAGE [--motion M] [--method X] [--init search|JSON|warp.json]
                  [--template-mask FILE] [--image-mask FILE] [--out aligned.png]
                  [--warp-out warp.json] [--max-iters N] [--tol T] [--levels L|auto]
                  [--blur-sigma S|auto] [--interpolation linear|cubic]
        Align IMAGE to TEMPLATE (PNG, JPEG, TIFF; 8/16-bit or float; grey or colour),
        print a one-line summary, and optionally write the aligned image (IMAGE's dtype,
        TEMPLATE's size, 0 where the warp leaves IMAGE; not written when the alignment
        fails) and the warp as JSON. Without ``--init``, a template smaller than the image
        (in either dimension) is first found by a global translation search
        (``init="search"``); otherwise the start is the identity. Masks are image files
        of the template's / image's size: non-zero pixels are used.
    ecc-jax stack INPUT --out DIR|FILE.tif|FILE.mp4 [--reference first|mean|INDEX|PATH]
                  [--motion M] [--method X] [--batch-size B] [--levels L|auto]
                  [--max-iters N] [--on-failure last|identity] [--no-track] [--csv PATH]
                  [--overwrite] [--fps F] [--side-by-side] [--grey]
        Align every frame of a folder of images (sorted by name), a multi-page TIFF, a
        video (mp4, avi, mov, mkv) or a .npy stack to a reference
        (:func:`ecc_jax.align_stack`), write the aligned stack (a multi-page TIFF, a video,
        or a folder of frame_NNNNNN.png/.tif; optionally each input frame beside its
        aligned one) and the per-frame CSV of warps, rho, status and iterations; an
        existing CSV with the same settings is resumed. A frame that fails the success
        rule is listed with the reason and kept (a failed status with the fallback warp,
        a rule failure with its own warp).
    ecc-jax paper [--trials N] [--sigma-p S ...] [--methods M ...] [--out DIR]
                  [--image PATH] [--j-max J] [--j-cumulative J] [--seed K]
                  [--experiments noise photometric cumulative] [--quick] [--no-progress]
        The paper's simulations (Sec. IV, Figs. 1-3: MSD, PoC, cumulative PoC of
        FA-ECC, IC-ECC, FA-LK and SIC; ``skimage.data.camera()`` stands in for the
        unavailable "Takeo" image): figures as PNG, the numbers as results.json and CSV
        (:mod:`ecc_jax.paper`).

Options not given (``--max-iters``, ``--tol``, ``--levels``, ``--blur-sigma``) take the
library's defaults (:func:`ecc_jax.align`).

Warps follow the library's convention: a 3x3 matrix mapping template (x, y, 1) to image
coordinates (OpenCV's ``warpMatrix``). A warp JSON file is ``{"warp": 3x3 list, "motion",
"method", "rho", "status", "iterations"}``; ``--init`` also accepts a bare 3x3 or 2x3 list,
in a file or inline (``--init '[[1, 0, 118], [0, 1, 103]]'``).

The success rule that decides exit code 1 is :func:`ecc_jax.cli.rule.verdict` (its
module says what it checks and why). Each command is one module: :mod:`.align`,
:mod:`.stack`, :mod:`.demo`, :mod:`.paper`; :mod:`.main` builds the parser and runs them.

Compiled code is cached in ``~/.cache/ecc_jax`` (set ``ECC_JAX_NO_CACHE=1`` to disable).

Exit codes: 0 success; 1 an alignment failed the success rule (for ``stack``: any frame;
the outputs are still written), with the reason on stderr; 2 usage errors, unreadable or
unwritable files, bad JSON, masks of the wrong size.
"""

from .main import main

__all__ = ["main"]
