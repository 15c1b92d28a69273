"""Microscopy stacks, rigid and non-rigid: ecc_jax beside jnormcorre, pystackreg and OpenCV.

All peers run in their own venv (``--peers``, through ``benchmarks/peers.py``) on the same
frames; every frame is registered to frame 0; times are for the whole stack after
compilation (a warm-up run first), frames/s and error medians over ``--repeats`` rounds
(non-rigid: each round the peers' process, then each ecc_jax run, in turn).

* **Rigid**: a ``SimData`` stack of jnormcorre's simulator (100 frames of 128x128, shot
  noise 0.1, sub-pixel jitter). jnormcorre rigid, pystackreg and OpenCV as in
  ``bench_rigid.py``; ecc_jax ``ej.align_stack(frames, 0, motion="translation")`` (CSV,
  reading and tracking included). Error: max(|dx|, |dy|) against the true shifts.
* **Non-rigid** (issue 29): ``--frames`` frames of 256x256 made from ``SimData``'s base
  image (a static pixel-scale N(0, 1) background plus blobs), frame k the base seen through
  a known smooth field (``ecc_jax.synthetic.nonrigid_pair``: a shift of up to 2 px each
  way and two sinusoids per component of amplitude 0.8-1.6 px, wavelengths 150-300 px),
  relit, with noise of sigma 0.2 (the background's is 1). Frame 0 is the undeformed base.
  jnormcorre piecewise rigid (its own dense field; its timed call returns the registered
  frames), the rigid peers (a constant field), ecc_jax ``ej.align_stack(frames, 0,
  freeform=(4, 4), out=csv)`` (B-spline, defaults; CSV, reading and tracking in the time),
  the same followed by ``ej.warp_stack`` (the aligned frames, as jnormcorre returns them),
  ``ej.align_freeform_batch`` (in memory) and ``ej.align_stack(..., patches=(4, 4),
  out=csv)``; fields are built from the results after the timing. Error: RMS of
  |field - true| over the interior (16 px margin), median over frames 1..N-1.
* **Imaging regimes** (issue 29): each class of ``tests/regimes.py`` (natural photo,
  astronomy, calcium imaging, cells, histology, fundus, phantom, document, fine texture,
  binary shapes), 256x256, both images interpolated views with noise sigma 2 on both
  (:func:`view_pair`): the B-spline and the patches (defaults) beside jnormcorre piecewise
  rigid; interior field RMS, one pair per class.
* **Natural frame** (issue 29): the astronaut (grey), 256x256, seen through
  ``nonrigid_field``'s smooth field (up to about 4 px: rotation 1 degree, a shift, 3 px
  sinusoids), noise sigma 2.2 grey levels: each system's interior field RMS.

Run: ``python benchmarks/bench_microscopy.py --peers ../peers/bin/python`` (``--repeats 3``;
``--notebook-data notebooks/data/jnormcorre_astronaut.npz`` refreshes the notebook's copy of
jnormcorre's natural-frame field; ``--regime-stacks`` also times a stack of views per class of
``tests/regimes.py``, ``align_stack(freeform=(4, 4))`` against jnormcorre piecewise rigid).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time

import jax
import numpy as np

import ecc_jax as ej
from ecc_jax.synthetic import nonrigid_pair

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_rigid import errors, peer  # noqa: E402

MARGIN = 16
RIGID_PEERS = ("jnormcorre", "pystackreg", "opencv")


def field_rms(field, true) -> float:
    inside = np.s_[MARGIN:-MARGIN, MARGIN:-MARGIN]
    error = np.linalg.norm(np.asarray(field, np.float64) - true, axis=-1)[inside]
    return float(np.sqrt(np.mean(error**2)))


def nonrigid_stack(base: np.ndarray, n: int, size: int, seed: int = 0):
    """(frames (n, size, size) float32, true fields (n, size, size, 2)), frame 0 the base."""
    rng = np.random.default_rng(seed)
    frames, fields = [], []
    for k in range(n):
        spec = dict(
            amplitude=2 * rng.uniform(0.8, 1.6) if k else 0.0,
            wavelength=rng.uniform(150, 300) / size,
            rotation=0.0,
            shift=tuple(rng.uniform(-2, 2, 2)) if k else (0.0, 0.0),
        )
        template, image, true = nonrigid_pair(size, image=base, noise=0.18, seed=seed + k, **spec)
        # nonrigid_pair relights to 0.9 I + 10: undone, as SimData's frames are not relit
        # (the DFT peers' correlations are not invariant to it; ECC is).
        frames.append(template if k == 0 else (image - 10) / 0.9)
        fields.append(true)
    return np.stack(frames), np.stack(fields)


def timed(run, repeats: int, warm: bool = True):
    """(result, median seconds) of ``run()`` after one untimed warm-up (unless ``warm``)."""
    if warm:
        jax.block_until_ready(run())
    seconds = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = jax.block_until_ready(run())
        seconds.append(time.perf_counter() - start)
    return result, statistics.median(seconds)


def constant_fields(shifts, shape) -> np.ndarray:
    shifts = np.asarray(shifts, np.float64)[:, None, None, :]
    return np.broadcast_to(shifts, (len(shifts), *shape, 2))


def peers_on(python: str, tmp: str, frames: np.ndarray, repeats: int, pw: bool) -> dict:
    """The peers on ``frames``: {name: (shifts or fields, median seconds)}."""
    path = os.path.join(tmp, "frames.npz")
    np.savez(path, frames=frames)
    found = {}
    for _ in range(repeats):
        report = os.path.join(tmp, "rigid.json")
        peer(python, "align", path, report)
        with open(report) as f:
            result = json.load(f)
        found["versions"] = result["versions"]
        for name in RIGID_PEERS:
            found.setdefault(name, ([], []))[1].append(result[name]["seconds"])
            found[name] = (result[name]["shifts"], found[name][1])
        if pw:
            out = os.path.join(tmp, "pw.npz")
            peer(python, "pwrigid", path, out)
            result = np.load(out)
            times = found.get("jnormcorre pw-rigid", (None, []))[1]
            found["jnormcorre pw-rigid"] = (result["fields"], [*times, float(result["seconds"])])
    return {k: v if k == "versions" else (v[0], statistics.median(v[1])) for k, v in found.items()}


def rigid_rows(python: str, tmp: str, repeats: int) -> tuple[list[tuple], dict]:
    path = os.path.join(tmp, "sim.npz")
    peer(python, "simulate", path, "--shot-noise", "0.1", "--frames", "100", "--size", "128")
    data = np.load(path)
    frames, truth = data["frames"], data["truth"]
    found = peers_on(python, tmp, frames, repeats, pw=False)
    csv = os.path.join(tmp, "out.csv")

    def ours():
        if os.path.exists(csv):
            os.remove(csv)
        return ej.align_stack(frames, 0, motion="translation", out=csv, progress=False).warps

    warps, seconds = timed(ours, repeats)
    versions = found.pop("versions")
    found["ecc_jax align_stack translation"] = (np.asarray(warps)[:, :2, 2], seconds)
    n = len(frames)
    rows = [(k, n / s, float(np.median(errors(shifts, truth)))) for k, (shifts, s) in found.items()]
    return rows, versions


def nonrigid_rows(python: str, tmp: str, frames, true, repeats: int) -> list[tuple]:
    """Each round the peers (one process), then each ecc_jax run once: timed in turn."""

    csv = os.path.join(tmp, "nonrigid.csv")

    def stack(**model):  # as a user runs it, the CSV written (both files)
        stem = os.path.splitext(csv)[0]
        for path in (csv, stem + ".patches.csv", stem + ".freeform.csv"):
            if os.path.exists(path):
                os.remove(path)
        return ej.align_stack(frames, 0, out=csv, progress=False, **model)

    def aligned(res):  # the aligned frames, as jnormcorre's registration returns them
        return res, np.concatenate(list(ej.warp_stack(frames, res)))

    def stack_fields(res):
        return np.stack([res.field(k) for k in range(len(frames))])

    # name: (the timed run, its fields from its result, untimed)
    runs = {
        "ecc_jax align_stack(freeform=(4, 4)) (B-spline, CSV)": (
            lambda: stack(freeform=(4, 4)),
            stack_fields,
        ),
        "ecc_jax align_stack(freeform=(4, 4)) + warp_stack (aligned frames)": (
            lambda: aligned(stack(freeform=(4, 4))),
            lambda out: stack_fields(out[0]),
        ),
        "ecc_jax align_freeform_batch (B-spline 4x4)": (
            lambda: ej.align_freeform_batch(frames[0], frames).field,
            np.asarray,
        ),
        "ecc_jax align_stack(patches=(4, 4)) (CSV)": (lambda: stack(patches=(4, 4)), stack_fields),
    }
    for run, _ in runs.values():
        jax.block_until_ready(run())  # compiles, untimed
    seconds, fields = {}, {}
    for _ in range(repeats):
        found = peers_on(python, tmp, frames, 1, pw=True)
        found.pop("versions")
        for name, (result, s) in found.items():
            rigid = not name.endswith("pw-rigid")
            fields[name] = constant_fields(result, frames.shape[1:]) if rigid else result
            seconds.setdefault(name, []).append(s)
        for name, (run, fields_of) in runs.items():
            result, s = timed(run, 1, warm=False)
            fields[name] = fields_of(result)
            seconds.setdefault(name, []).append(s)
    rows = []
    for name, found in fields.items():
        errors_ = [field_rms(f, t) for f, t in zip(found[1:], true[1:], strict=True)]
        rows.append((name, len(frames) / statistics.median(seconds[name]), np.median(errors_)))
    return rows


def natural_frame():
    """(template, image, true field): the astronaut frame of the natural-frame rows (and of
    ``notebooks/nonrigid.ipynb``), its relighting undone for the DFT peer."""
    from skimage import color, data

    scene = (color.rgb2gray(data.astronaut()) * 255).astype(np.float32)
    template, image, true = nonrigid_pair(256, image=scene)
    return template, (image - 10) / 0.9, true


def natural_rows(python: str, tmp: str, notebook_data: str | None) -> list[tuple]:
    template, image, true = natural_frame()
    found = peers_on(python, tmp, np.stack([template, image]), 1, pw=True)
    if notebook_data:  # jnormcorre's field on this frame, for the notebook (no peer there)
        np.savez_compressed(
            notebook_data, field=found["jnormcorre pw-rigid"][0][1].astype(np.float16)
        )
    fields = {
        "jnormcorre pw-rigid": found["jnormcorre pw-rigid"][0][1],
        "ecc_jax align_freeform (B-spline 4x4)": ej.align_freeform(template, image).field,
        "ecc_jax align_patches (4x4 translation)": ej.align_patches(template, image).field,
        "ecc_jax align_patches (4x4 affine)": ej.align_patches(
            template, image, motion="affine"
        ).field,
    }
    return [(name, field_rms(field, true)) for name, field in fields.items()]


def view_pair(scene: np.ndarray, shift=(0.37, -0.21), seed: int = 11, field=None):
    """(template, image, true field) where both are interpolated, noisy views of ``scene``:
    the template ``scene`` shifted by a sub-pixel ``shift`` (cubic), noise sigma 2; the image
    ``scene`` through ``nonrigid_pair``'s field (its defaults, or the options ``field``), noise
    sigma 2. The field template -> image is ``g(y) = f(y - s) - s`` (f the image's field, s
    the shift), resampled cubically."""
    from scipy.ndimage import map_coordinates

    s = np.asarray(shift)
    zero = dict(amplitude=0.0, rotation=0.0, shift=tuple(s))
    _, template, _ = nonrigid_pair(256, image=scene, noise=2.0, seed=seed, **zero)
    _, image, f = nonrigid_pair(256, image=scene, noise=2.0, seed=seed + 1, **(field or {}))
    q = np.mgrid[0:256, 0:256].astype(float)
    at = [q[0] - s[1], q[1] - s[0]]
    g = [map_coordinates(f[..., c], at, order=3, mode="nearest") for c in (0, 1)]
    # nonrigid_pair relights both to 0.9 I + 10: undone for the DFT peer
    return (template - 10) / 0.9, (image - 10) / 0.9, np.stack(g, axis=-1) - s


def regime_rows(python: str, tmp: str) -> list[tuple]:
    """Every class of ``tests/regimes.py``, both images views: (class, {system: (rms, note)})."""
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
    import regimes

    rng = np.random.default_rng(0)
    rows = []
    for name, make in regimes.CLASSES.items():
        scene = np.asarray(make(rng), np.float32)  # grey levels 0..255
        template, image, true = view_pair(scene)
        found = peers_on(python, tmp, np.stack([template, image]), 1, pw=True)
        res = ej.align_freeform(template, image)
        status = "" if int(res.status) == 0 else ej.Status.describe(res.status)
        systems = {
            "ecc_jax B-spline": (field_rms(res.field, true), status),
            "ecc_jax patches": (field_rms(ej.align_patches(template, image).field, true), ""),
            "jnormcorre pw-rigid": (field_rms(found["jnormcorre pw-rigid"][0][1], true), ""),
        }
        rows.append((name, systems))
    return rows


def regime_stack(scene: np.ndarray, n: int, seed: int = 0):
    """(frames, true fields) of ``n`` 256x256 views of ``scene``: frame 0 :func:`view_pair`'s
    template, frame k its image through a random field of :func:`nonrigid_stack`'s kind."""
    rng = np.random.default_rng(seed)
    frames, fields = [view_pair(scene)[0]], [np.zeros((256, 256, 2))]
    for k in range(1, n):
        spec = dict(
            amplitude=2 * rng.uniform(0.8, 1.6),
            wavelength=rng.uniform(150, 300) / 256,
            rotation=0.0,
            shift=tuple(rng.uniform(-2, 2, 2)),
        )
        _, image, true = view_pair(scene, seed=11 + 2 * k, field=spec)
        frames.append(image)
        fields.append(true)
    return np.asarray(frames, np.float32), np.asarray(fields)


def regime_stack_rows(python: str, tmp: str, n: int, repeats: int) -> list[tuple]:
    """Per class of ``tests/regimes.py``, a stack of views (:func:`regime_stack`):
    ``align_stack(freeform=(4, 4))`` with its CSV and jnormcorre piecewise rigid, in turn.
    Rows: (class, ecc_jax frames/s, jnormcorre's, their RMS, frames not CONVERGED)."""
    import regimes  # tests/, on the path since regime_rows

    csv = os.path.join(tmp, "regime.csv")

    def ours(frames):
        for path in (csv, os.path.splitext(csv)[0] + ".freeform.csv"):
            if os.path.exists(path):
                os.remove(path)
        return ej.align_stack(frames, 0, out=csv, progress=False, freeform=(4, 4))

    rng = np.random.default_rng(0)
    rows = []
    for name, make in regimes.CLASSES.items():
        frames, true = regime_stack(np.asarray(make(rng), np.float32), n)
        ours(frames)  # compiles, untimed
        seconds, peer_seconds = [], []
        for _ in range(repeats):
            found = peers_on(python, tmp, frames, 1, pw=True)
            peer_fields, s = found["jnormcorre pw-rigid"]
            peer_seconds.append(s)
            res, s = timed(lambda f=frames: ours(f), 1, warm=False)
            seconds.append(s)
        ours_rms = np.median([field_rms(res.field(k), true[k]) for k in range(1, n)])
        peer_rms = np.median([field_rms(peer_fields[k], true[k]) for k in range(1, n)])
        failed = int(np.sum(np.asarray(res.status)[1:] != 0))
        fps = [n / statistics.median(t) for t in (seconds, peer_seconds)]
        rows.append((name, *fps, ours_rms, peer_rms, failed))
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--peers", required=True, help="the Python of the peers' venv")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--notebook-data", help="write jnormcorre's natural-frame field here")
    parser.add_argument(
        "--regime-stacks", action="store_true", help="also time a stack per imaging regime"
    )
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        rigid, versions = rigid_rows(args.peers, tmp, args.repeats)
        print(
            f"# ecc_jax {ej.__version__}, jax {jax.__version__} ({jax.default_backend()}), "
            f"numpy {np.__version__}, Python {platform.python_version()}; peers "
            + ", ".join(f"{k} {v}" for k, v in versions.items())
            + f"; medians of {args.repeats} rounds"
        )
        print("\n## Rigid: SimData, 100 frames of 128x128, shot noise 0.1\n")
        print("| system | frames/s | median error px |\n|---|---|---|")
        for name, fps, error in rigid:
            print(f"| {name} | {fps:.0f} | {error:.4f} |", flush=True)
        base_path = os.path.join(tmp, "base.npy")
        peer(args.peers, "base", base_path, "--size", "320")
        frames, true = nonrigid_stack(np.load(base_path), args.frames, 256)
        print(f"\n## Non-rigid: {args.frames} frames of 256x256 from SimData's base image\n")
        print("| system | frames/s | median field RMS px |\n|---|---|---|")
        for name, fps, error in nonrigid_rows(args.peers, tmp, frames, true, args.repeats):
            print(f"| {name} | {fps:.0f} | {error:.4f} |", flush=True)
        print("\n## Imaging regimes: both images interpolated views, noise on both\n")
        print("| class | ecc_jax B-spline | ecc_jax patches (4x4) | jnormcorre pw-rigid |")
        print("|---|---|---|---|")
        for name, found in regime_rows(args.peers, tmp):
            cells = [f"{rms:.3f}{f' ({note})' if note else ''}" for rms, note in found.values()]
            print(f"| {name} | " + " | ".join(cells) + " |", flush=True)
        print("\n## Natural frame: astronaut 256x256, smooth field up to about 4 px\n")
        print("| system | field RMS px |\n|---|---|")
        for name, error in natural_rows(args.peers, tmp, args.notebook_data):
            print(f"| {name} | {error:.4f} |", flush=True)
        if args.regime_stacks:
            print(f"\n## Regime stacks: {args.frames} frames of views per class\n")
            print(
                "| class | ecc_jax align_stack(freeform=(4, 4)) frames/s | jnormcorre pw-rigid "
                "frames/s | ratio | ecc_jax field RMS px | jnormcorre field RMS px | "
                "ecc_jax frames not CONVERGED |"
            )
            print("|---|---|---|---|---|---|---|")
            for name, ours, theirs, rms, peer_rms, failed in regime_stack_rows(
                args.peers, tmp, args.frames, args.repeats
            ):
                print(
                    f"| {name} | {ours:.0f} | {theirs:.0f} | {ours / theirs:.2f}x | "
                    f"{rms:.3f} | {peer_rms:.3f} | {failed} |",
                    flush=True,
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
