"""ecc_jax: parametric image alignment by Enhanced Correlation Coefficient maximization.

Evangelidis & Psarakis, "Parametric Image Alignment Using Enhanced Correlation
Coefficient Maximization", IEEE TPAMI 30(10), 2008, doi:10.1109/TPAMI.2008.113.
Conventions: see :mod:`ecc_jax.sampling`.
"""

from importlib.metadata import PackageNotFoundError, version

from . import experiments, gram
from .align import align
from .batch import align_batch
from .bspline import bspline_field
from .freeform import FreeformAlignment, align_freeform, align_freeform_batch
from .io import open_stack
from .matrices import apply_warp, corner_error, scale_warp
from .methods import METHODS, AbstractMethod
from .objective import ecc
from .patches import PatchAlignment, align_patches, patch_field
from .results import Alignment, Status
from .sampling import gaussian_blur, image_gradients, pyramid_down, warp_field, warp_image
from .search import masked_ncc, search_translation
from .stack import StackAlignment, align_stack, warp_stack
from .stack.freeform import FreeformStackAlignment
from .stack.patches import PatchStackAlignment
from .warps import MOTIONS, Motion, compose, get_motion, inverse

try:
    __version__ = version("ecc-jax")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"

__all__ = [
    "METHODS",
    "MOTIONS",
    "AbstractMethod",
    "Alignment",
    "FreeformAlignment",
    "FreeformStackAlignment",
    "Motion",
    "PatchAlignment",
    "PatchStackAlignment",
    "StackAlignment",
    "Status",
    "__version__",
    "align",
    "align_batch",
    "align_freeform",
    "align_freeform_batch",
    "align_patches",
    "align_stack",
    "apply_warp",
    "bspline_field",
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
    "patch_field",
    "pyramid_down",
    "scale_warp",
    "search_translation",
    "warp_field",
    "warp_image",
    "warp_stack",
]
