"""A side CSV beside a stack CSV: the per-frame columns of a non-rigid run, resumed with it.

A run with ``patches=`` or ``freeform=`` writes its stack CSV (:class:`~.table.Table`) and a
second CSV beside it, ``<csv stem><suffix>``: a first line ``<tag>{settings JSON}`` (the run's
settings, those of the stack CSV), a header line, and one row per frame, ``frame`` first.
:class:`SideTables` appends both chunk by chunk (the side CSV first, so a killed run leaves
it at least as long as the stack CSV) and resumes both from where the stack CSV stops;
:mod:`.patches` and :mod:`.freeform` say what the columns are.
"""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np

from .table import StackAlignment, Table


def table_fields(table: StackAlignment) -> dict:
    """The fields of a :class:`StackAlignment` (to build a subclass from it)."""
    return {f.name: getattr(table, f.name) for f in dataclasses.fields(StackAlignment)}


class SideTables:
    """The stack CSV (:class:`~ecc_jax.stack.table.Table`) and a side CSV beside it,
    appended together (the side CSV first) and resumed together.

    A subclass names the side CSV (``tag``, ``suffix``, ``holds``), the result's extra
    fields (``fields``, ``result_type``) and how rows are written and read back
    (:meth:`columns`, :meth:`format_rows`, :meth:`parse`, :meth:`empty`).
    """

    tag: str  # the first line's start, before the settings JSON
    suffix: str  # the side CSV's name: the stack CSV's stem and this
    holds: str  # what it holds, for messages
    fields: tuple[str, ...]  # the result's fields that go to the side CSV
    result_type: type  # the StackAlignment subclass of the result

    def __init__(self, path, settings: dict, chunk_size: int):
        self.main = Table(path, settings, chunk_size)
        self.settings = settings
        self.path = None if path is None else self.path_of(path)
        self.writes = self.main.writes
        self.parts: list[dict] = [self.empty()]
        self.started = False
        if self.main.done:
            self._resume()

    @classmethod
    def path_of(cls, path) -> str:
        """The side CSV beside the stack CSV ``path``: ``<stem><suffix>``."""
        return os.path.splitext(os.fspath(path))[0] + cls.suffix

    def columns(self) -> list[str]:
        """The header's column names, ``frame`` first."""
        raise NotImplementedError

    def format_rows(self, part: dict, first: int) -> str:
        """The lines of the frames ``first, first + 1, ...`` of ``part`` (the ``fields``)."""
        raise NotImplementedError

    def parse(self, rows: list[list[str]]) -> dict:
        """The ``fields`` of rows read back (each row's fields after ``frame``)."""
        raise NotImplementedError

    def empty(self) -> dict:
        """The ``fields`` of no frame."""
        raise NotImplementedError

    def _resume(self) -> None:
        if not (os.path.exists(self.path) and os.path.getsize(self.path) > 0):
            raise ValueError(
                f"{self.path!r} is missing: it holds {self.holds} of the run in "
                f"{self.main.path!r}; delete that too to start over"
            )
        rows, offsets = self._read()
        n = self.main.done
        if len(rows) < n:
            raise ValueError(
                f"{self.path!r} holds {len(rows)} frames, its CSV {n}: delete both to start over"
            )
        if self.writes:
            with open(self.path, "r+b") as f:
                f.truncate(offsets[n])
        self.parts.append(self.parse(rows[:n]))
        self.started = True

    def _read(self) -> tuple[list[list[str]], list[int]]:
        """The complete rows of the side CSV (fields after ``frame``) and the byte offset
        where each ends; a last line without its newline (a run killed while writing) is
        ignored. ValueError for other settings or a malformed line."""
        name = repr(str(self.path))
        with open(self.path, "rb") as f:
            first, header = f.readline(), f.readline()
            if not first.startswith(self.tag.encode()) or not header.endswith(b"\n"):
                raise ValueError(f"{name} is not an align_stack CSV of {self.holds}")
            if json.loads(first[len(self.tag) :]) != json.loads(json.dumps(self.settings)):
                raise ValueError(f"{name} holds a run with other settings than its CSV")
            width = len(self.columns())
            if header.decode().rstrip("\n").split(",") != self.columns():
                raise ValueError(f"{name}: the header is not that of these settings")
            offsets, rows = [len(first) + len(header)], []
            for k, line in enumerate(f):
                if not line.endswith(b"\n"):
                    break
                fields = line.decode().rstrip("\n").split(",")
                if len(fields) != width or fields[0] != str(k):
                    raise ValueError(f"{name}, row of frame {k}: malformed")
                rows.append(fields[1:])
                offsets.append(offsets[-1] + len(line))
        return rows, offsets

    @property
    def done(self) -> int:
        return self.main.done

    def append(self, rows: StackAlignment) -> None:
        part = {k: getattr(rows, k) for k in self.fields}
        if self.writes:
            with open(self.path, "a" if self.started else "w", newline="") as f:
                if not self.started:
                    f.write(self.tag + json.dumps(self.settings) + "\n")
                    f.write(",".join(self.columns()) + "\n")
                f.write(self.format_rows(part, self.done))
            self.started = True
        self.parts.append(part)
        self.main.append(rows)

    def result(self) -> StackAlignment:
        arrays = {k: np.concatenate([p[k] for p in self.parts]) for k in self.fields}
        return self.result_type(**table_fields(self.main.result()), **arrays)
