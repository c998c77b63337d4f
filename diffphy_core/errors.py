"""Typed errors that tell the user which file, which field, what is wrong and how to fix it."""
from __future__ import annotations


class DiffPhyError(Exception):
    """Base class for errors meant for the user (the CLI prints them without a traceback)."""


class InputError(DiffPhyError):
    """A file the user gave us is unusable.

    The message always names the file, the field (key, column, joint...) when there is one,
    what was expected and found, and what to do about it.
    """

    def __init__(self, path, problem: str, fix: str = "", field: str | None = None):
        self.path = str(path) if path is not None else "<input>"
        self.field = field
        self.problem = problem
        self.fix = fix
        where = f"{self.path}" + (f", field '{field}'" if field else "")
        msg = f"{where}: {problem}"
        if fix:
            msg += f" Fix: {fix}"
        super().__init__(msg)


class NumericalError(DiffPhyError):
    """A simulation or gradient became NaN/inf and could not be recovered."""


class Cancelled(DiffPhyError):
    """The user cancelled a long operation (the best result so far is kept by the caller)."""
