"""``ecc-jax demo``: align a built-in pair with a known warp and draw the outcome.

The pair is :func:`ecc_jax.synthetic.demo_pair`; the picture is a 5-panel montage:
template | image | aligned | |difference| before | |difference| after, each difference
taken after the least-squares gain and bias fit of that panel's image to the template (so
re-lighting is not shown as residual). The command succeeds when the success rule passes
and the corner error is at most 1 px.
"""

from __future__ import annotations

import argparse

import numpy as np

import ecc_jax as ej

from ..synthetic import DEMO_SIZE, demo_pair
from .errors import CliError
from .files import write_image
from .rule import verdict

DIFF_WHITE = 2.0  # a |difference| of 2 template standard deviations is white
PANEL_GAP = 4  # px of white between montage panels
LABEL_HEIGHT = 16  # px of the label band above the panels


def add_parser(commands) -> None:
    """The ``demo`` command's options."""
    demo = commands.add_parser("demo", help="align a built-in example and write a picture")
    demo.add_argument("--out", default="demo.png", help="output PNG (default: %(default)s)")
    demo.add_argument("--seed", type=int, default=0, help="noise seed (default: %(default)s)")
    demo.set_defaults(run=run_demo)


def run_demo(args: argparse.Namespace) -> int:
    """The ``demo`` command: align the demo pair, print the outcome, write the montage."""
    template, image, true_warp = demo_pair(args.seed)
    res = ej.align(template, image, motion="affine", method="fa-ecc", uncertainty=True)
    status = ej.Status(int(res.status))
    warp = np.asarray(res.warp, dtype=np.float64)
    both = ej.warp_image(np.stack([image, np.ones_like(image)], -1), warp, template.shape)
    aligned, valid = np.asarray(both[..., 0]), np.asarray(both[..., 1]) > 0.5
    error = float(ej.corner_error(np.asarray(true_warp, float), warp, template.shape))
    n = DEMO_SIZE
    print(f"ecc-jax demo: camera ({n}x{n}), affine warp, gain 0.8, bias 20, noise sigma 3")
    with np.printoptions(precision=5, suppress=True):
        print(f"true warp (template -> image):\n{true_warp[:2]}")
        print(f"recovered warp:\n{warp[:2]}")
    print(f"status {status.name}, rho {float(res.rho):.5f}, {int(res.iterations)} iterations")
    print(f"corner error {error:.4f} px")
    corner_std = " ".join(f"{v:.4f}" for v in np.asarray(res.corner_std))
    print(f"corner std (predicted from the noise) {corner_std} px")
    montage = _demo_montage(template, image, aligned, valid)
    write_image(args.out, montage)
    print(f"wrote {args.out}: template | image | aligned | |diff| before | |diff| after")
    ok, reason = verdict(res, template.shape, image.shape)
    if not ok:
        raise CliError(f"alignment failed: {reason}", code=1)
    if error > 1.0:
        raise CliError(f"alignment failed: corner error {error:.3g} px > 1 px", code=1)
    return 0


def gain_bias_residual(template: np.ndarray, x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``|template - (g x + b)|`` (H, W), 0 outside ``valid``: the residual after the gain g
    and bias b that fit ``x`` to ``template`` by least squares over the ``valid`` pixels
    (the photometric change ECC is invariant to, so it is not shown as misalignment)."""
    t, v = template[valid], x[valid]
    v_centred = v - v.mean()
    gain = v_centred @ (t - t.mean()) / max(v_centred @ v_centred, 1e-12)
    bias = t.mean() - gain * v.mean()
    return np.where(valid, np.abs(template - (gain * x + bias)), 0.0)


def _demo_montage(template, image, aligned, valid) -> np.ndarray:
    """The 5 labelled panels as one uint8 grey image; both |diff| panels are gain/bias fitted
    residuals on one scale (``DIFF_WHITE`` template standard deviations = white)."""
    everywhere = np.ones(template.shape, dtype=bool)
    white = 255 / (DIFF_WHITE * template.std())
    panels = [
        ("template", template),
        ("image", image),
        ("aligned", np.where(valid, aligned, 0.0)),
        ("|diff| before", gain_bias_residual(template, image, everywhere) * white),
        ("|diff| after", gain_bias_residual(template, aligned, valid) * white),
    ]
    return montage([p for _, p in panels], [name for name, _ in panels])


def montage(panels, labels) -> np.ndarray:
    """Equal-size grey panels side by side, ``PANEL_GAP`` apart, labelled in a top band.

    Panel values are grey levels (clipped to 0..255). The result has shape
    ``(LABEL_HEIGHT + h, n * w + (n - 1) * PANEL_GAP)``, dtype uint8.
    """
    h, w = panels[0].shape
    n = len(panels)
    out = np.full((LABEL_HEIGHT + h, n * w + (n - 1) * PANEL_GAP), 255, dtype=np.uint8)
    for k, panel in enumerate(panels):
        x0 = k * (w + PANEL_GAP)
        out[LABEL_HEIGHT:, x0 : x0 + w] = np.clip(np.rint(panel), 0, 255).astype(np.uint8)
    return _draw_labels(out, labels, w)


def _draw_labels(img: np.ndarray, labels, width: int) -> np.ndarray:
    """Write each label at the top-left of its panel (Pillow, a scikit-image dependency)."""
    from PIL import Image, ImageDraw

    canvas = Image.fromarray(img)
    draw = ImageDraw.Draw(canvas)
    for k, label in enumerate(labels):
        draw.text((k * (width + PANEL_GAP) + 2, 2), label, fill=0)
    return np.asarray(canvas)
