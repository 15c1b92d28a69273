"""Frames per second of non-rigid alignment by patches: ``align_stack(patches=...)`` against
rigid ``align_stack`` and a loop of ``cv2.findTransformECC`` doing the same patch alignments.

The stack is ``ecc_jax.synthetic.nonrigid_stack``: ``--frames`` frames of ``--size`` x
``--size`` (default 512) cut from ``skimage.data.camera()`` upscaled to 1.25x (so the border
has content), frame i seen through a known smooth non-rigid field (a global rotation and
shift plus low-frequency sinusoids, growing to 3 px at the last frame; gain 0.9, bias 10,
noise sigma 2), float32. Every frame is aligned to frame 0, single scale, no prefilter
(OpenCV ``gaussFiltSize=1``), exactly ``--iterations`` iterations per alignment (ecc_jax
``tol=0``; OpenCV criteria ``(COUNT | EPS, iterations, -1)``):

* ``rigid``: ``align_stack(frames, motion="affine")``: one global affine warp per frame;
* ``patches``: ``align_stack(frames, motion="affine", patches=(4, 4))``: the global affine
  warp, then a 4x4 grid of translation patches (192 px, overlap 0.5) each aligned to the
  frame resampled once through the global warp, all 16 in one ``vmap``; the dense field by
  bicubic interpolation of the patch displacements;
* ``OpenCV patches``: the loop a user would write: ``findTransformECC`` affine of the whole
  frame, then ``findTransformECC`` ``MOTION_TRANSLATION`` of each patch of frame 0 against the
  whole frame from the global warp in patch coordinates (OpenCV warps by the whole 2x3
  matrix and updates its translation: the same model), the field built by the same
  ``ej.patch_field``.

Both ecc_jax runs track (each chunk starts from the last good warp); OpenCV starts every
frame from its predecessor's global warp. Timed end to end over the stack (in memory), after
an untimed warm-up (ecc_jax: one chunk, which compiles; OpenCV: one frame). Accuracy: RMS
over the frames and the interior (half a patch from the border) of |field - true field|, px.

Run: ``python benchmarks/bench_patches.py`` (32 frames); ``--frames 8`` for a quick run.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=32, help="stack length (default 32)")
    p.add_argument("--size", type=int, default=512, help="frame side, px (default 512)")
    p.add_argument("--grid", type=int, default=4, help="patches per side (default 4)")
    p.add_argument("--iterations", type=int, default=30, help="iterations (default 30)")
    p.add_argument("--batch-size", type=int, default=8, help="align_stack chunk (default 8)")
    return p.parse_args(argv)


def make_stack(n: int, size: int):
    from skimage import data, transform

    from ecc_jax.synthetic import nonrigid_stack

    scene = transform.rescale(data.camera().astype(np.float32), 1.25, preserve_range=True)
    return nonrigid_stack(n, size, image=scene)


def field_rms(fields, true, margin: int) -> float:
    inside = np.s_[:, margin:-margin, margin:-margin]
    error = np.linalg.norm(np.asarray(fields) - true, axis=-1)[inside]
    return float(np.sqrt(np.mean(error**2)))


def opencv_patches(frames, grid, iterations):
    """(global warps (n, 3, 3), patch warps (n, gy, gx, 3, 3) in template coordinates, failures)."""
    import cv2

    from ecc_jax.patches import patch_boxes

    (ys, xs), (ph, pw) = patch_boxes(frames.shape[1:3], grid, 0.5)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, iterations, -1)
    n = len(frames)
    globals_ = np.tile(np.eye(3), (n, 1, 1))
    patches = np.tile(np.eye(3), (n, *grid, 1, 1))
    G = np.eye(2, 3, dtype=np.float32)
    template = frames[0]
    failures = 0
    for k, frame in enumerate(frames):
        try:
            _, G = cv2.findTransformECC(template, frame, G, cv2.MOTION_AFFINE, criteria, None, 1)
        except cv2.error:
            failures += 1
        globals_[k, :2] = G
        for i, y in enumerate(ys):
            for j, x in enumerate(xs):
                offset = np.array([[1.0, 0.0, x], [0.0, 1.0, y], [0.0, 0.0, 1.0]])
                W = (globals_[k] @ offset)[:2].astype(np.float32)
                patch = np.ascontiguousarray(template[y : y + ph, x : x + pw])
                try:
                    _, W = cv2.findTransformECC(
                        patch, frame, W, cv2.MOTION_TRANSLATION, criteria, None, 1
                    )
                except cv2.error:
                    failures += 1
                P = np.eye(3)
                P[:2] = W
                patches[k, i, j] = P @ np.linalg.inv(offset)
    return globals_, patches, failures


def main(argv=None) -> None:
    args = parse_args(argv)
    import cv2
    import jax

    import ecc_jax as ej
    from ecc_jax.patches import patch_centres

    frames, true = make_stack(args.frames, args.size)
    grid = (args.grid, args.grid)
    shape = frames.shape[1:3]
    centres = patch_centres(shape, grid)
    margin = int(np.ceil(args.size / args.grid * 1.5)) // 2
    options = dict(
        motion="affine",
        batch_size=args.batch_size,
        max_iters=args.iterations,
        tol=0.0,
        levels=1,
        blur_sigma=0.0,
        progress=False,
    )
    rows = []

    def timed(label, run, fields_of):
        run(frames[: args.batch_size])  # warm-up: compiles
        start = time.perf_counter()
        result = run(frames)
        seconds = time.perf_counter() - start
        rows.append((label, args.frames / seconds, field_rms(fields_of(result), true, margin)))

    grid_of = np.stack(np.meshgrid(np.arange(shape[1]), np.arange(shape[0])), axis=-1)

    def rigid_fields(res):
        return [
            np.asarray(ej.apply_warp(W, grid_of.reshape(-1, 2).astype(float))).reshape(*shape, 2)
            - grid_of
            for W in res.warps
        ]

    timed("ecc_jax rigid `align_stack`", lambda f: ej.align_stack(f, **options), rigid_fields)
    timed(
        f"ecc_jax `align_stack(patches={grid})`",
        lambda f: ej.align_stack(f, patches=grid, **options),
        lambda res: [res.field(k) for k in range(len(res))],
    )

    def opencv(f):
        return opencv_patches(f, grid, args.iterations)

    def opencv_fields(result):
        globals_, patches, _ = result
        pairs = zip(globals_, patches, strict=True)
        return [np.asarray(ej.patch_field(g, p, centres, shape)) for g, p in pairs]

    timed("OpenCV loop (`findTransformECC` per patch)", opencv, opencv_fields)

    print(
        f"\n{args.frames} frames {args.size}x{args.size}, {grid[0]}x{grid[1]} patches, "
        f"{args.iterations} iterations per alignment; jax {jax.__version__} "
        f"({jax.default_backend()}), OpenCV {cv2.__version__}, {platform.processor() or 'cpu'} "
        f"x{os.cpu_count()}\n"
    )
    print("| run | frames/s | field RMS error inside (px) |")
    print("|---|---:|---:|")
    for label, fps, rms in rows:
        print(f"| {label} | {fps:.2f} | {rms:.3f} |")


if __name__ == "__main__":
    main()
