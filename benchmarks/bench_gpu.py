"""Throughput on an accelerator: aligned pairs per second for every method and batch size.

Measures, for each workload of ``bench_opencv.py`` (``paper``: a 100x100 template in a
512x512 image, 15 iterations; ``video``: 256x256 to 256x256, 30 iterations), each method of
``ej.METHODS`` and each batch size B (default 256, 1024, 4096):

* ``pairs/s``: B over the median time of one call of ``jax.jit(ej.align_batch)`` (whole
  batch at once on an accelerator; ``--paths vmap`` adds ``jax.jit(jax.vmap(ej.align))``,
  the same program there), compiled ahead and warmed up, inputs already on the device;
  affine, ``tol=0`` (exactly the workload's iterations), ``levels=1``, ``blur_sigma=0``,
  float32;
* ``x OpenCV``: that throughput over OpenCV's single-core throughput on the same workload:
  ``cv2.findTransformECC`` (FA-ECC) with ``cv2.setNumThreads(1)``, a Python loop over the
  first ``--cv-pairs`` pairs (default 32), timed in the same run on this machine's CPU;
* ``err px``: median over the batch of the largest template-corner distance to the true
  warp; ``ok``: pairs with an ok status and a finite warp;
* memory: XLA's account of the compiled call (``memory_analysis()``: arguments +
  temporaries + outputs), in GiB and MiB per pair; the device's ``peak_bytes_in_use`` over
  the whole run is printed last (where the backend reports it).

Precision: float32 dots (the einsums of the Gram matrices and Hessians) run at
``jax_default_matmul_precision``, by default XLA's, which on recent NVIDIA GPUs may be
TF32; ``--matmul-precision highest`` asks for full float32 (compare the ``err px``).

Pairs: ``make_pairs`` generates ``--distinct`` pairs (default 256) on the host, and larger
batches repeat them (pair k is pair k mod distinct), tiled on the device. Every compile
runs ahead, in a thread pool, before any timing (compile seconds are wall time under that
contention). A configuration that fails, or whose call needs more memory than the device
has free, gets a row saying so and the run goes on.

Run: ``bash benchmarks/gpu.sh`` on the device machine (it installs what is needed);
``JAX_PLATFORMS=cpu python benchmarks/bench_gpu.py --quick`` is a CPU smoke run (B = 4, 8,
8 distinct pairs, 4 OpenCV pairs, 1 repeat).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from bench_methods import cpu_model
from bench_opencv import (
    WORKLOADS,
    corner_errors,
    ecc_jax_fn,
    format_header,
    format_row,
    make_pairs,
    opencv_run,
    time_call,
)

PATHS = ("align_batch", "vmap")
COLUMNS = (
    ("workload", "workload", "{}"),
    ("B", "batch", "{}"),
    ("method", "method", "{}"),
    ("path", "path", "{}"),
    ("pairs/s", "rate", "{:.4g}"),
    ("x OpenCV 1 core", "ratio", "{:.3g}"),
    ("err px", "err", "{:.2e}"),
    ("ok", "ok", "{}"),
    ("compile s", "compile_s", "{:.1f}"),
    ("XLA GiB", "gib", "{:.3g}"),
    ("MiB/pair", "mib", "{:.3g}"),
)
EMPTY = dict(rate=np.nan, ratio=np.nan, err=np.nan, compile_s=np.nan, gib=np.nan, mib=np.nan)


def device_memory() -> dict:
    """The default device's allocator statistics ({} where the backend keeps none)."""
    import jax

    return jax.devices()[0].memory_stats() or {}


def opencv_row(w, templates, images, inits, truths, repeats: int) -> dict:
    """OpenCV's single-core throughput on the given pairs (a table row)."""
    import cv2

    cv2.setNumThreads(1)
    warps, ok = opencv_run(templates, images, inits, w.iterations)  # also the warm-up
    seconds = time_call(lambda: opencv_run(templates, images, inits, w.iterations), repeats)
    err = corner_errors(warps, truths, w.template)
    n = len(templates)
    return dict(
        EMPTY,
        workload=w.name,
        batch=n,
        method="OpenCV fa-ecc",
        path="1 CPU thread",
        rate=n / seconds,
        ratio=1.0,
        err=float(np.median(err[ok])) if ok.any() else np.nan,
        ok=f"{ok.sum()}/{n}",
    )


def compile_job(job):
    """(compiled, seconds) or (exception, seconds) for one (workload, B, method, path)."""
    import jax

    w, B, method, path = job
    spec = jax.ShapeDtypeStruct
    args = (
        spec((B, w.template, w.template), np.float32),
        spec((B, w.image, w.image), np.float32),
        spec((B, 3, 3), np.float32),
    )
    start = time.perf_counter()
    try:
        compiled = ecc_jax_fn(w.iterations, path, method).lower(*args).compile()
    except Exception as err:  # reported in the table; the other configurations go on
        compiled = err
    return compiled, time.perf_counter() - start


def run_one(job, compiled, compile_s, args, truths, repeats: int, cv_rate: float) -> dict:
    """Time one compiled configuration on ``args`` (a table row)."""
    import jax

    import ecc_jax as ej

    w, B, method, path = job
    row = dict(EMPTY, workload=w.name, batch=B, method=method, path=path, compile_s=compile_s)
    if isinstance(compiled, Exception):
        return dict(row, ok=f"compile failed: {type(compiled).__name__}: {compiled}"[:160])
    memory = compiled.memory_analysis()
    total = memory.argument_size_in_bytes + memory.temp_size_in_bytes + memory.output_size_in_bytes
    row.update(gib=total / 2**30, mib=total / B / 2**20)
    stats = device_memory()
    # the arguments are already on the device
    free = stats.get("bytes_limit", np.inf) - stats.get("bytes_in_use", 0)
    if total - memory.argument_size_in_bytes > free:
        return dict(row, ok=f"skipped: needs {total / 2**30:.1f} GiB, {free / 2**30:.1f} free")
    try:
        res = jax.block_until_ready(compiled(*args))  # warm-up, untimed
        seconds = time_call(lambda: jax.block_until_ready(compiled(*args)), repeats)
    except Exception as err:
        return dict(row, ok=f"run failed: {type(err).__name__}: {err}"[:160])
    warps = np.asarray(res.warp, np.float64)
    ok = ej.Status.ok(np.asarray(res.status)) & np.all(np.isfinite(warps), axis=(1, 2))
    err = corner_errors(warps, truths, w.template)
    return dict(
        row,
        rate=B / seconds,
        ratio=B / seconds / cv_rate,
        err=float(np.median(err[ok])) if ok.any() else np.nan,
        ok=f"{ok.sum()}/{B}",
    )


def run_workload(w, args, emit) -> None:
    import jax
    import jax.numpy as jnp

    distinct = min(args.distinct, max(args.batches))
    start = time.perf_counter()
    templates, images, inits, truths = make_pairs(w, distinct)
    print(f"# {w.name}: {distinct} pairs made in {time.perf_counter() - start:.1f} s", flush=True)
    jobs = [(w, B, m, p) for B in args.batches for m in args.methods for p in args.paths]
    cv_rate = np.nan
    if args.cv_pairs:  # before the compiles, which would compete for the CPU
        n = min(args.cv_pairs, distinct)
        cv = opencv_row(w, templates[:n], images[:n], inits[:n], truths[:n], args.repeats)
        emit(cv)
        cv_rate = cv["rate"]
    start = time.perf_counter()
    with ThreadPoolExecutor(args.workers) as pool:
        compiled = list(pool.map(compile_job, jobs))
    print(f"# {w.name}: compiled {len(jobs)} in {time.perf_counter() - start:.0f} s", flush=True)
    on_device = [jax.device_put(jnp.asarray(a, jnp.float32)) for a in (templates, images, inits)]
    for B in args.batches:
        index = np.arange(B) % distinct
        batch = [jax.block_until_ready(a[index]) for a in on_device]  # tiled on the device
        for job, (fn, seconds) in zip(jobs, compiled, strict=True):
            if job[1] == B:
                emit(run_one(job, fn, seconds, batch, truths[index], args.repeats, cv_rate))
        del batch


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[256, 1024, 4096])
    parser.add_argument("--methods", nargs="+", default=None, help="default: ej.METHODS")
    parser.add_argument("--paths", nargs="+", default=["align_batch"], choices=PATHS)
    parser.add_argument("--workloads", nargs="+", default=list(WORKLOADS), choices=WORKLOADS)
    parser.add_argument("--distinct", type=int, default=256, help="pairs made; B repeats them")
    parser.add_argument("--cv-pairs", type=int, default=32, help="OpenCV's pairs (0: none)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, default=min(16, os.cpu_count() or 1))
    parser.add_argument("--matmul-precision", default=None, help="jax_default_matmul_precision")
    parser.add_argument("--require-accelerator", action="store_true", help="exit 2 on the CPU")
    parser.add_argument("--out", default=None, help="also write the table here (Markdown)")
    parser.add_argument("--quick", action="store_true", help="smoke run: B = 4 8, 1 repeat")
    args = parser.parse_args(argv)
    if args.quick:  # new defaults; options given still win
        parser.set_defaults(batches=[4, 8], distinct=8, cv_pairs=4, repeats=1)
        args = parser.parse_args(argv)

    import jax
    import jaxlib.version

    if args.matmul_precision:
        jax.config.update("jax_default_matmul_precision", args.matmul_precision)
    import ecc_jax as ej

    args.methods = args.methods or list(ej.METHODS)
    if args.require_accelerator and jax.default_backend() == "cpu":
        print(f"no accelerator: jax.devices() = {jax.devices()}", file=sys.stderr)
        return 2
    try:
        import cv2

        opencv = f"OpenCV {cv2.__version__}, 1 thread on {cpu_model()}"
    except ImportError:
        args.cv_pairs, opencv = 0, "OpenCV not installed: no OpenCV rows or ratios"
    lines = [
        f"# ecc_jax {ej.__version__}, jax {jax.__version__}, jaxlib {jaxlib.version.__version__}, "
        f"Python {platform.python_version()}, numpy {np.__version__}",
        f"# jax.devices() = {jax.devices()} ({jax.devices()[0].device_kind})",
        f"# {opencv}; jax_default_matmul_precision = {jax.config.jax_default_matmul_precision}",
        f"# affine, float32, tol=0, levels=1, blur_sigma=0; median of {args.repeats} repeats; "
        f"{args.distinct} distinct pairs tiled to B; compiles: {args.workers} threads",
    ]
    for name in args.workloads:
        w = WORKLOADS[name]
        lines.append(f"# {name}: {w.description}, {w.iterations} iterations")
    lines.append(format_header(COLUMNS))
    print("\n".join(lines), flush=True)

    def emit(row: dict) -> None:
        lines.append(format_row(row, COLUMNS))
        print(lines[-1], flush=True)
        write(lines)  # row by row: a run stopped at its time limit keeps its rows

    def write(lines) -> None:
        if args.out:
            with open(args.out, "w") as f:
                f.write("\n".join(lines) + "\n")

    start = time.perf_counter()
    for name in args.workloads:
        run_workload(WORKLOADS[name], args, emit)
    footer = [f"# benchmark wall time: {time.perf_counter() - start:.0f} s"]
    stats = device_memory()
    if "peak_bytes_in_use" in stats:
        footer.append(
            f"# device peak_bytes_in_use over the run: {stats['peak_bytes_in_use'] / 2**30:.2f}"
            f" GiB (bytes_limit {stats.get('bytes_limit', 0) / 2**30:.1f} GiB)"
        )
    print("\n".join(footer), flush=True)
    write(lines + footer)
    return 0


if __name__ == "__main__":
    sys.exit(main())
