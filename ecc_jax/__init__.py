"""ecc_jax: parametric image alignment by Enhanced Correlation Coefficient maximization.

Evangelidis & Psarakis, "Parametric Image Alignment Using Enhanced Correlation
Coefficient Maximization", IEEE TPAMI 30(10), 2008, doi:10.1109/TPAMI.2008.113.
Conventions: see :mod:`ecc_jax.sampling`.
"""

from importlib.metadata import PackageNotFoundError, version

from . import experiments, gram, uncertainty
from .align import align, align_batch
from .io import open_stack
from .methods import METHODS, AbstractMethod
from .objective import ecc
from .results import Alignment, Status
from .sampling import gaussian_blur, image_gradients, pyramid_down, warp_image
from .search import masked_ncc, search_translation
from .stack import StackAlignment, align_stack, warp_stack
from .warps import (
    MOTIONS,
    Motion,
    apply_warp,
    compose,
    corner_error,
    get_motion,
    inverse,
    scale_warp,
)

try:
    __version__ = version("ecc-jax")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"

__all__ = [
    "METHODS",
    "MOTIONS",
    "AbstractMethod",
    "Alignment",
    "Motion",
    "StackAlignment",
    "Status",
    "__version__",
    "align",
    "align_batch",
    "align_stack",
    "apply_warp",
    "compose",
    "corner_error",
    "ecc",
    "experiments",
    "gaussian_blur",
    "get_motion",
    "gram",
    "image_gradients",
    "inverse",
    "masked_ncc",
    "open_stack",
    "pyramid_down",
    "scale_warp",
    "search_translation",
    "uncertainty",
    "warp_image",
    "warp_stack",
]
