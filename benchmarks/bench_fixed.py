"""The per-pair fixed cost of an alignment, measured on its own, against one iteration.

On the paper's workload (a 100x100 template in a 512x512 image, ``bench_opencv.py``) the
image is 26x the template: anything done to the whole image once per pair (conversion,
masking, packing, prefiltering, a pyramid) rivals the iterations, which touch only the
template's pixels. Per pair, in one run, with the pairs already on the device:

* ``iteration``: the cost of one FA-ECC iteration, ``T(max_iters=16) - T(max_iters=1)``
  over 15;
* ``fixed``: ``T(max_iters=0)``, what an alignment costs besides its iterations (building
  the problem, the start offsets' pass, the final rho's two passes, the result);
* ``+ blur``: ``T(max_iters=0, blur_sigma=1)`` minus ``fixed``: prefiltering both images;
* ``+ pyramid``: ``T(max_iters=0, levels=3, blur_sigma="auto")`` minus ``fixed``: the
  two coarser levels (strided blur, their own passes);
* ``host inputs``: ``ej.align`` of NumPy arrays pair by pair minus the same of device
  arrays (the conversion of the caller's inputs);
* OpenCV's fixed part, ``T(1) - (T(15) - T(1)) / 14`` of ``cv2.findTransformECC`` (its
  gradients and conversions of the whole image).

ecc_jax's batched times are ``jax.jit(jax.vmap(ej.align))`` or ``ej.align_batch`` over B
pairs, divided by B. Run: ``python benchmarks/bench_fixed.py [--batch 64]``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from functools import partial

from bench_opencv import WORKLOADS, ecc_jax_fn, make_pairs, opencv_run, time_call


def per_pair(fn, args, repeats: int) -> float:
    """Median time of one call of the compiled ``fn`` on ``args``, per pair (ms)."""
    import jax

    compiled = fn.lower(*args).compile()
    jax.block_until_ready(compiled(*args))
    return 1e3 * time_call(lambda: jax.block_until_ready(compiled(*args)), repeats) / len(args[0])


def single_ms(templates, images, inits, repeats: int) -> float:
    """``ej.align`` pair by pair on the given arrays (ms per pair, median of ``repeats``)."""
    import jax

    import ecc_jax as ej

    align = partial(ej.align, motion="affine", max_iters=0, tol=0.0, levels=1, blur_sigma=0.0)
    jax.block_until_ready(align(templates[0], images[0], init=inits[0]))

    def run():
        for t, i, w in zip(templates, images, inits, strict=True):
            jax.block_until_ready(align(t, i, init=w).warp)

    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append((time.perf_counter() - start) / len(templates))
    return 1e3 * statistics.median(times)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)

    import jax
    import jax.numpy as jnp

    w = WORKLOADS["paper"]
    t, i, w0, _ = make_pairs(w, args.batch)
    device = [jax.device_put(jnp.asarray(a, jnp.float32)) for a in (t, i, w0)]
    print(f"# paper workload ({w.description}), B = {args.batch}, ms per pair, float32")
    print("| path | iteration | fixed | + blur (sigma 1) | + pyramid (3 levels) |")
    print("|---|---|---|---|---|")
    for path in ("vmap", "align_batch"):
        T = {n: per_pair(ecc_jax_fn(n, path), device, args.repeats) for n in (0, 1, 16)}
        blur = per_pair(ecc_jax_fn(0, path, blur_sigma=1.0), device, args.repeats)
        pyramid = per_pair(ecc_jax_fn(0, path, levels=3, blur_sigma="auto"), device, args.repeats)
        iteration = (T[16] - T[1]) / 15
        print(
            f"| {path} | {iteration:.3f} | {T[0]:.3f} | {blur - T[0]:.3f} | {pyramid - T[0]:.3f} |"
        )
    n = min(16, args.batch)
    on_host = single_ms(t[:n], i[:n], w0[:n], args.repeats)
    pairs = [[jax.device_put(x) for x in a[:n]] for a in device]  # (no slicing in the loop)
    on_device = single_ms(*pairs, args.repeats)
    print(
        f"# ej.align pair by pair, max_iters=0: NumPy inputs {on_host:.3f} ms, device arrays "
        f"{on_device:.3f} ms; host inputs cost {on_host - on_device:.3f} ms"
    )
    cv = {
        n: 1e3 * time_call(lambda n=n: opencv_run(t, i, w0, n), args.repeats) / args.batch
        for n in (1, w.iterations)
    }
    cv_iteration = (cv[w.iterations] - cv[1]) / (w.iterations - 1)
    print(
        f"# OpenCV: {cv_iteration:.3f} ms per iteration, fixed {cv[1] - cv_iteration:.3f} ms, "
        f"{cv[w.iterations]:.3f} ms for {w.iterations} iterations"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
