"""User-facing errors: one clear line, naming the file (and row) and the problem."""
from __future__ import annotations


class HdrsffError(Exception):
    """An error caused by the user's input or options.

    The CLI prints ``str(err)`` on one line and exits non-zero, without a traceback.
    """


class InputError(HdrsffError):
    """Bad input data: a missing or unreadable file, a malformed manifest, ..."""

    def __init__(self, path, problem: str, row: int | None = None):
        self.path = str(path)
        self.row = row
        self.problem = problem
        where = self.path if row is None else f"{self.path}, row {row}"
        super().__init__(f"{where}: {problem}")


class Cancelled(Exception):
    """Raised by a progress callback to stop a reconstruction (a viewer's Cancel button).

    The runner stops its threads before letting it through (:func:`hdrsff.runner.run`); not an
    :class:`HdrsffError`: nothing is wrong with the input.
    """
