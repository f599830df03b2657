"""Errors raised on bad input.

Every error that a user can cause with a file or an argument is an :class:`InputError`. Its
message is one line naming the file, the field and the offending value, and the CLI turns it
into exit status 2.
"""

from __future__ import annotations

import os


class InputError(ValueError):
    """Bad input: a file, a column, a config key or an argument that cannot be used.

    Args:
        path: the file (or directory, or config) the problem is in; ``None`` for arguments.
        message: what is wrong, e.g. ``"column 'x' row 12: value nan is not finite"``.
    """

    def __init__(self, path: str | os.PathLike | None, message: str):
        self.path = None if path is None else os.fspath(path)
        self.message = " ".join(str(message).split())
        super().__init__(f"{self.path}: {self.message}" if self.path else self.message)

    def __reduce__(self):
        # Raised in a worker process, it must unpickle in the parent with both arguments
        # (subclasses included, whatever their own signature).
        return (_restore, (type(self), self.path, self.message))


def _restore(cls, path, message):
    error = cls.__new__(cls)
    InputError.__init__(error, path, message)
    return error


class Terminated(SystemExit):
    """SIGTERM, raised where the process is so that every temporary output is removed; its
    code is the shell's 143."""


class TrainingDiverged(RuntimeError):
    """A non-finite loss or gradient: training stops, keeping the last good checkpoint."""
