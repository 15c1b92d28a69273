"""The per-frame table of a stack run: :class:`StackAlignment`, its CSV, and resuming.

The CSV (``align_stack(out=...)``, :meth:`StackAlignment.to_csv`) is a first line
``# ecc_jax.align_stack {settings JSON}``, a header
``frame,m00,m01,m02,m10,m11,m12[,m20,m21,m22],rho,status,iterations`` (the warp row-major,
OpenCV's warpMatrix; 9 entries for homographies), then with ``uncertainty=True``
``corner_std0,corner_std1,corner_std2,corner_std3`` (px, :attr:`ecc_jax.Alignment.corner_std`;
``nan`` for a failed frame), and one row per frame, floats written as
``repr`` so they read back exactly. :class:`Table` appends it chunk by chunk and resumes a
run from it.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os

import jax
import numpy as np

from ..results import Status
from .options import ALIGN_OPTIONS

__all__ = ["StackAlignment"]

CSV_TAG = "# ecc_jax.align_stack "  # the first line of a stack CSV: this tag and the settings


@dataclasses.dataclass(frozen=True, eq=False)
class StackAlignment:
    """The per-frame table of :func:`ecc_jax.align_stack` (host numpy arrays, leading axis N).

    Attributes:
        warps: (N, 3, 3) float64; ``warps[i]`` maps reference (x, y, 1) to frame i's
            coordinates (OpenCV's ``warpMatrix``). A failed frame holds its fallback warp.
        rho: (N,) float64 correlation coefficient at the warp ``align`` returned.
        status: (N,) int32 :class:`~ecc_jax.Status` codes; a failed frame keeps its own.
        iterations: (N,) int32 iterations at the finest pyramid level.
        settings: the run's settings, as in the CSV's first line (motion, reference,
            batch size, tracking, fallback, align options, the stack's size).
        corner_std: (N, 4) float64, with ``uncertainty=True``: the standard deviation (px)
            of the reference's corners mapped by each frame's warp
            (:attr:`ecc_jax.Alignment.corner_std`; NaN for a failed frame, and for every
            frame without ``uncertainty``).

    Examples:
        >>> from ecc_jax.synthetic import shaky_stack
        >>> frames, true = shaky_stack(8, 32)  # (8, 32, 32): frame i = frame 0 seen through true[i]
        >>> res = ej.align_stack(frames, motion="euclidean", batch_size=4, progress=False)
        >>> len(res), res.warps.dtype, res.rho.shape, res.status.dtype
        (8, dtype('float64'), (8,), dtype('int32'))
        >>> res.settings["motion"]
        'euclidean'
    """

    warps: np.ndarray
    rho: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    settings: dict
    corner_std: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.status)

    @property
    def ok(self) -> np.ndarray:
        """(N,) bool: the status is CONVERGED or MAX_ITERS (:meth:`ecc_jax.Status.ok`).

        Examples:
            >>> from ecc_jax.synthetic import shaky_stack
            >>> frames, true = shaky_stack(8, 32)  # frame i = frame 0 seen through true[i]
            >>> res = ej.align_stack(frames, motion="euclidean", batch_size=4, progress=False)
            >>> res.ok
            array([ True,  True,  True,  True,  True,  True,  True,  True])
        """
        return np.asarray(Status.ok(self.status), dtype=bool)

    @property
    def failed(self) -> np.ndarray:
        """(F,) int64 indices of the frames whose alignment failed (they hold the fallback warp).

        Examples:
            >>> from ecc_jax.synthetic import shaky_stack
            >>> frames, true = shaky_stack(8, 32)
            >>> frames[5] = 0.0  # a blank frame: DEGENERATE
            >>> res = ej.align_stack(frames, motion="euclidean", batch_size=4, progress=False)
            >>> res.failed, ej.Status.describe(res.status[5])
            (array([5]), 'DEGENERATE')
            >>> bool(np.array_equal(res.warps[5], res.warps[4]))  # on_failure="last"
            True
        """
        return np.flatnonzero(~self.ok)

    def to_csv(self, path) -> None:
        """Write the table as CSV (the format of ``align_stack(out=...)``, resumable).

        Args:
            path: the file to write (a str or path-like); overwritten if it exists.

        Examples:
            >>> import os, tempfile
            >>> from ecc_jax.synthetic import shaky_stack
            >>> frames, true = shaky_stack(8, 32)  # frame i = frame 0 seen through true[i]
            >>> res = ej.align_stack(frames, motion="euclidean", batch_size=4, progress=False)
            >>> with tempfile.TemporaryDirectory() as tmp:
            ...     res.to_csv(os.path.join(tmp, "warps.csv"))
            ...     print(open(os.path.join(tmp, "warps.csv")).readlines()[1].strip())
            frame,m00,m01,m02,m10,m11,m12,rho,status,iterations
        """
        with open(path, "w", newline="") as f:
            f.write(_csv_header(self.settings))
            f.write(_csv_rows(self, 0))

    @classmethod
    def from_csv(cls, path) -> StackAlignment:
        """Read a table written by :meth:`to_csv` or ``align_stack(out=...)``.

        Args:
            path: the CSV file (a str or path-like).

        Returns:
            The :class:`StackAlignment`, exactly as written (floats round-trip).

        Raises:
            ValueError: for a file that is not such a CSV or has a malformed row.

        Examples:
            >>> import os, tempfile
            >>> from ecc_jax.synthetic import shaky_stack
            >>> frames, true = shaky_stack(8, 32)  # frame i = frame 0 seen through true[i]
            >>> res = ej.align_stack(frames, motion="euclidean", batch_size=4, progress=False)
            >>> with tempfile.TemporaryDirectory() as tmp:
            ...     res.to_csv(os.path.join(tmp, "warps.csv"))
            ...     again = ej.StackAlignment.from_csv(os.path.join(tmp, "warps.csv"))
            >>> bool(np.array_equal(again.warps, res.warps)), again.settings == res.settings
            (True, True)
        """
        table, _ = _read_csv(path)
        return table


TABLE_FIELDS = ("warps", "rho", "status", "iterations", "corner_std")


def _empty_table(settings: dict) -> StackAlignment:
    empty = np.zeros(0)
    ints = empty.astype(np.int32)
    return StackAlignment(np.zeros((0, 3, 3)), empty, ints, ints, settings, np.zeros((0, 4)))


def _concat(parts: list[StackAlignment]) -> StackAlignment:
    arrays = {f: np.concatenate([getattr(p, f) for p in parts]) for f in TABLE_FIELDS}
    return StackAlignment(**arrays, settings=parts[0].settings)


def _slice(table: StackAlignment, start: int, stop: int) -> StackAlignment:
    arrays = {f: getattr(table, f)[start:stop] for f in TABLE_FIELDS}
    return StackAlignment(**arrays, settings=table.settings)


# ----------------------------------------------------------------------------- CSV
def _warp_columns(motion: str) -> list[str]:
    """OpenCV's warpMatrix entries, row-major: 2x3 (6) or, for homographies, 3x3 (9)."""
    rows = 3 if motion == "homography" else 2
    return [f"m{r}{c}" for r in range(rows) for c in range(3)]


def _with_uncertainty(settings: dict) -> bool:
    return bool(settings.get("options", {}).get("uncertainty", False))


def _std_columns(settings: dict) -> list[str]:
    return [f"corner_std{k}" for k in range(4)] if _with_uncertainty(settings) else []


def _csv_header(settings: dict) -> str:
    columns = ["frame", *_warp_columns(settings["motion"]), "rho", "status", "iterations"]
    columns += _std_columns(settings)
    return CSV_TAG + json.dumps(settings) + "\n" + ",".join(columns) + "\n"


def _csv_rows(table: StackAlignment, first: int) -> str:
    """One line per frame; floats as ``repr`` so they read back exactly."""
    entries = len(_warp_columns(table.settings["motion"]))
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    stds = table.corner_std if _with_uncertainty(table.settings) else np.zeros((len(table), 0))
    for k in range(len(table)):
        warp = table.warps[k].reshape(9)[:entries]
        writer.writerow(
            [
                first + k,
                *(repr(float(v)) for v in warp),
                repr(float(table.rho[k])),
                Status.describe(table.status[k]),
                int(table.iterations[k]),
                *(repr(float(v)) for v in stds[k]),
            ]
        )
    return out.getvalue()


def _read_csv(path) -> tuple[StackAlignment, list[int]]:
    """The table in ``path`` and the byte offset where each complete row ends.

    A last line without its newline (a run killed while writing) is ignored.
    """
    with open(path, "rb") as f:
        tag, columns = f.readline(), f.readline()
        if not tag.startswith(CSV_TAG.encode()) or not columns.endswith(b"\n"):
            raise ValueError(f"{str(path)!r} is not an align_stack CSV (no '{CSV_TAG.strip()}')")
        try:
            settings = json.loads(tag[len(CSV_TAG) :])
            entries = len(_warp_columns(settings["motion"]))
            n_std = len(_std_columns(settings))
        except (ValueError, KeyError) as err:
            raise ValueError(f"{str(path)!r}: unreadable settings line: {err}") from None
        offsets, rows = [len(tag) + len(columns)], []
        for k, line in enumerate(f):
            if not line.endswith(b"\n"):
                break
            rows.append(_parse_row(line.decode(), k, entries, n_std, path))
            offsets.append(offsets[-1] + len(line))
    warps = np.tile(np.eye(3), (len(rows), 1, 1))
    warps.reshape(-1, 9)[:, :entries] = [r[0] for r in rows]
    table = StackAlignment(
        warps=warps,
        rho=np.array([r[1] for r in rows], dtype=np.float64),
        status=np.array([r[2] for r in rows], dtype=np.int32),
        iterations=np.array([r[3] for r in rows], dtype=np.int32),
        settings=settings,
        corner_std=np.array([r[4] if n_std else [np.nan] * 4 for r in rows]).reshape(-1, 4),
    )
    return table, offsets


def _parse_row(line: str, k: int, entries: int, n_std: int, path):
    fields = next(csv.reader([line]))
    try:
        if len(fields) != entries + 4 + n_std or int(fields[0]) != k:
            raise ValueError(f"expected frame {k} with {entries + 4 + n_std} fields")
        warp = [float(v) for v in fields[1 : 1 + entries]]
        rho, status, iterations = fields[1 + entries : 4 + entries]
        stds = [float(v) for v in fields[4 + entries :]]
        return warp, float(rho), Status[status].value, int(iterations), stds
    except (ValueError, KeyError) as err:
        raise ValueError(f"{str(path)!r}, row of frame {k}: {err}: {line.strip()!r}") from None


class Table:
    """The per-frame results so far, appended to the CSV ``path`` (if any) chunk by chunk.

    An existing, non-empty ``path`` with the same settings is resumed: its rows are kept up
    to the last whole chunk (rows past it, from a run killed mid-chunk, are cut off), and
    the run goes on from there. A new file is created with the first chunk, so a run that
    fails before aligning anything leaves none. Only process 0 writes (``jax.distributed``).
    """

    def __init__(self, path, settings: dict, chunk_size: int):
        self.path, self.settings, self.parts = path, settings, [_empty_table(settings)]
        self.writes = path is not None and jax.process_index() == 0
        self.started = path is not None and os.path.exists(path) and os.path.getsize(path) > 0
        if self.started:
            self._resume(chunk_size)

    def _resume(self, chunk_size: int) -> None:
        table, offsets = _read_csv(self.path)
        _check_same_settings(self.path, table.settings, self.settings)
        n = self.settings["frames"]
        keep = len(table) if len(table) == n else len(table) // chunk_size * chunk_size
        if self.writes:
            with open(self.path, "r+b") as f:
                f.truncate(offsets[keep])
        self.parts.append(_slice(table, 0, keep))

    @property
    def done(self) -> int:
        return sum(len(p) for p in self.parts)

    def result(self) -> StackAlignment:
        return _concat(self.parts)

    def append(self, rows: StackAlignment) -> None:
        if self.writes:
            with open(self.path, "a" if self.started else "w", newline="") as f:
                f.write("" if self.started else _csv_header(self.settings))
                f.write(_csv_rows(rows, self.done))
            self.started = True
        self.parts.append(rows)


def _flat(settings: dict) -> dict:
    """The settings with the align options as top-level keys."""
    return {**{k: v for k, v in settings.items() if k != "options"}, **settings.get("options", {})}


def _check_same_settings(path, found: dict, wanted: dict) -> None:
    # An align option newer than the CSV ran at its default there.
    found = {**found, "options": {**ALIGN_OPTIONS, **found.get("options", {})}}
    found, wanted = _flat(found), _flat(json.loads(json.dumps(wanted)))  # tuples as lists
    differ = [
        f"{key}: {found.get(key)!r} there, {wanted.get(key)!r} here"
        for key in sorted(set(found) | set(wanted))
        if found.get(key) != wanted.get(key)
    ]
    if differ:
        raise ValueError(
            f"out {str(path)!r} holds a run with other settings ({'; '.join(differ)}): "
            "delete it to start over, or choose another out"
        )
