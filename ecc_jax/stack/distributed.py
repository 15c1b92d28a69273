"""A stack run on several processes (``jax.distributed``): a lost process stops the others.

Under :func:`jax.distributed.initialize` every process calls :func:`ecc_jax.align_stack`
with the same arguments; the results of each chunk are gathered from every process
(:meth:`.mesh.Mesh.gather`, a collective). What JAX 0.10 does when a process dies
(``kill -9``, out of memory, a lost node), measured on the CPU (Gloo collectives):

* The collective fails at once on the others ("UNKNOWN: Gloo AllGather failed: ...
  Connection closed by peer", a :class:`jax.errors.JaxRuntimeError` or a ``ValueError``).
  :func:`collective` turns it into a :class:`ProcessLostError` that says what happened and
  what the CSV holds, and has the process exit with :data:`EXIT_LOST` when Python ends,
  without :func:`jax.distributed.shutdown`: that shutdown waits at a barrier for the dead
  process until the coordination service's heartbeat timeout (``heartbeat_timeout_seconds``
  of :func:`jax.distributed.initialize`, 100 s by default) and then aborts (SIGABRT).
* If the dead process is process 0, which runs the coordination service, the others abort
  at once (SIGABRT) with JAX's message "Terminating process because the JAX distributed
  service detected fatal errors ... another task died": a C++ fatal error, which Python
  cannot catch.
* A process that dies before the first collective, or one that hangs, is seen only by the
  heartbeats: the others abort after ``heartbeat_timeout_seconds``, with JAX's message.

:func:`check_same_start` makes every process agree on where a resumed run starts.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import re
import sys
from collections.abc import Callable, Iterator

import jax
import numpy as np
from jax.experimental import multihost_utils

__all__ = ["EXIT_LOST", "ProcessLostError"]

EXIT_LOST = 3  # the exit status of a process whose run lost another process
# A collective that lost a process fails with the runtime's status, "UNKNOWN: Gloo AllGather
# failed: ... Connection closed by peer" on the CPU, as a JaxRuntimeError or (when the next
# dispatch finds it) a ValueError. Another error (out of memory, a bad argument) is left as it is.
_STATUS = re.compile(r"^[A-Z_]+: ")
_LOST_SIGNS = ("gloo", "nccl", "peer", "connection", "unavailable", "heartbeat", "barrier")


class ProcessLostError(RuntimeError):
    """A collective across the processes of a ``jax.distributed`` run failed: another
    process has died or stopped.

    Raised by :func:`ecc_jax.align_stack` and :func:`ecc_jax.warp_stack` on the processes
    that are left; the message says which frames were being aligned and how many the CSV
    holds. The process then exits with status :data:`EXIT_LOST` (3) when Python ends,
    instead of waiting for the heartbeat timeout and aborting. Start every process again
    with the same command: the run resumes from the CSV.

    Examples:
        >>> try:  # doctest: +SKIP
        ...     res = ej.align_stack(frames, out="warps.csv")
        ... except ProcessLostError as err:
        ...     print(err)  # process 0 of 2: ... 'warps.csv' holds frames 0..15 ...
    """


@contextlib.contextmanager
def collective(doing: str | Callable[[], str]) -> Iterator[None]:
    """Run the block; a collective that fails because a process is gone raises
    :class:`ProcessLostError`.

    Args:
        doing: what the run was doing and what is saved, as one or more sentences (e.g.
            "while aligning frames 16..23. 'warps.csv' holds frames 0..15."), or a function
            that returns them when the collective fails.

    Raises:
        ProcessLostError: under ``jax.distributed`` with more than one process, for a
            runtime error that names a lost peer or connection; the process will then
            exit with :data:`EXIT_LOST` when Python ends.

    Examples:
        >>> with collective("while warping frames 0..7."):  # doctest: +SKIP
        ...     rows = mesh.gather(arrays, n)
    """
    try:
        yield
    except (jax.errors.JaxRuntimeError, ValueError) as err:
        if jax.process_count() == 1 or not _names_a_lost_process(err):
            raise
        _exit_without_shutdown()
        first = str(err).strip().splitlines()[0]
        doing = doing if isinstance(doing, str) else doing()
        raise ProcessLostError(
            f"process {jax.process_index()} of {jax.process_count()}: a collective across the "
            f"processes failed {doing} Another process has most likely died or stopped "
            f"({first}). The run is aborted; start every process again with the same "
            f"command to resume. This process exits with status {EXIT_LOST} when Python ends."
        ) from err


def check_same_start(done: int, out) -> None:
    """Check that every process resumes from the same frame (one collective).

    Every process reads ``out`` to resume; on a path that is not the same file for all of
    them (a node's local disk) they would align different chunks and never meet.

    Args:
        done: the frames this process found in ``out``.
        out: the CSV path, for the message.

    Raises:
        ValueError: if the processes found different counts.
    """
    if jax.process_count() == 1:
        return
    with collective(f"while comparing where each process resumes {os.fspath(out)!r}."):
        found = np.asarray(multihost_utils.process_allgather(np.int64(done))).ravel()
    if np.any(found != done):
        counts = ", ".join(f"process {k}: {int(n)}" for k, n in enumerate(found))
        raise ValueError(
            f"out {os.fspath(out)!r} holds different frame counts on the processes "
            f"({counts}): give a path every process sees (a shared filesystem)"
        )


def _names_a_lost_process(err: Exception) -> bool:
    text = str(err).strip()
    return bool(_STATUS.match(text)) and any(sign in text.lower() for sign in _LOST_SIGNS)


_exiting = False


def _exit_without_shutdown() -> None:
    """Exit with :data:`EXIT_LOST` when Python ends, before JAX's shutdown barrier.

    ``atexit`` runs the last registered first, so this runs before JAX's clean-up.
    """
    global _exiting
    if not _exiting:
        _exiting = True
        atexit.register(_exit_lost)


def _exit_lost() -> None:
    print(
        f"ecc_jax: a process of this jax.distributed run was lost; exiting with status "
        f"{EXIT_LOST} without jax.distributed.shutdown (it would wait for the dead process)",
        file=sys.stderr,
    )
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(EXIT_LOST)
