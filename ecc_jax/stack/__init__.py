"""Stacks: align every frame of a long stack to one reference, chunked, sharded, streamed.

:func:`ecc_jax.align_stack` and :func:`ecc_jax.warp_stack` (:mod:`.run`) read a stack a chunk
at a time (:mod:`.frames`; files are opened by :func:`ecc_jax.io.open_stack`), align each
chunk on a 1-D mesh of devices (:mod:`.mesh`) with the checked align options
(:mod:`.options`), and record the per-frame table, :class:`StackAlignment`, in a resumable
CSV (:mod:`.table`). Under ``jax.distributed``, a process that dies stops the others with a
:class:`ProcessLostError` (:mod:`.distributed`).
"""

from .distributed import ProcessLostError
from .run import align_stack, warp_stack
from .table import StackAlignment

__all__ = ["ProcessLostError", "StackAlignment", "align_stack", "warp_stack"]
