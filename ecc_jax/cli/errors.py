"""The one exception type of the ``ecc-jax`` commands."""

from __future__ import annotations


class CliError(Exception):
    """A user-facing error: ``message`` goes to stderr, ``code`` is the exit status
    (2: usage or file errors; 1: a failed alignment)."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code
