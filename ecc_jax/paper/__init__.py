"""The paper's simulations (Sec. IV) end to end: ``ecc-jax paper`` runs them and draws Figs. 1-3.

Three experiments, each selectable, on the protocol of :mod:`ecc_jax.experiments`
(affine warps, sigma_i = 8 grey levels, 5000 realisations by default):

- ``noise`` (Fig. 1): MSD in dB against the iteration for three sigma_p (panels a-c,
  conditioned on all methods converging, T_MSD = 1 px^2, j_max = 15) and the PoC against
  sigma_p (panel d).
- ``photometric`` (Fig. 2): the same with the distortion ``(I + 20)^0.9`` on the reference
  (solid lines) and on the warped image (dashed lines).
- ``cumulative`` (Fig. 3): the cumulative PoC against the iteration up to j_MAX = 100 for
  three sigma_p, (a) noise only with T_MSD = (1/18)^2 px^2, (b) distorted reference with
  T_MSD = (1/10)^2 px^2.

The paper's "Takeo" image is not available; ``skimage.data.camera()`` stands in for it.
A *run* is one scenario (photometric setting) at one sigma_p: its realisations are drawn
once, in chunks of 500, chunk c from ``fold_in(key(seed, scenario, sigma_p), c)`` (so every
method sees the same pairs, Fig. 3(a) sees the pairs of Fig. 1, a sigma_p's pairs do not
depend on the other sigma_p listed, and the first 500 k realisations of a longer run are
those of a shorter one), and every method aligns
them for the largest iteration count any selected experiment needs; an experiment reads
the first ``j_max + 1`` columns of e(j) (with ``tol = 0`` the first iterations of a longer
run are those of a shorter one). The figure code only reads the JSON-able results, so the
figures can be redrawn from ``results.json`` (:func:`draw_figures`).

The modules: :mod:`.runner` (the settings, the plan of runs, running them), :mod:`.outputs`
(``results.json``, the CSVs, the summary table), :mod:`.figures` (Figs. 1-3). The command
line is :mod:`ecc_jax.cli.paper`.
"""

from .figures import COLOURS, MARKERS, draw_figures
from .outputs import LABELS, metadata, summary_table, write_csvs, write_json
from .runner import (
    DEFAULT_METHODS,
    EXPERIMENTS,
    FIGURES,
    Settings,
    View,
    chunk_sizes,
    run_experiments,
    runs_needed,
    views,
)

__all__ = [
    "COLOURS",
    "DEFAULT_METHODS",
    "EXPERIMENTS",
    "FIGURES",
    "LABELS",
    "MARKERS",
    "Settings",
    "View",
    "chunk_sizes",
    "draw_figures",
    "metadata",
    "run_experiments",
    "runs_needed",
    "summary_table",
    "views",
    "write_csvs",
    "write_json",
]
