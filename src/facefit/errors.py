"""Exceptions raised by facefit.

Every error about user input derives from :class:`FacefitError`, so the CLI can print a
one-line message and exit non-zero instead of showing a traceback.
"""

from __future__ import annotations

from os import PathLike


class FacefitError(Exception):
    """Base class of every error facefit raises about its input."""


class FileFormatError(FacefitError):
    """A file is missing, truncated, corrupted or not in the expected format.

    Parameters
    ----------
    path
        The offending file.
    problem
        What is wrong, ideally as "expected X, found Y".
    """

    def __init__(self, path: str | PathLike, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")

    def __reduce__(self):  # pickled by its arguments (e.g. back from a worker process)
        return type(self), (self.path, self.problem)


class InvalidInputError(FacefitError, ValueError):
    """An argument has the wrong shape, type or value."""


class FittingError(FacefitError):
    """Fitting could not proceed (e.g. a scan has no usable correspondences)."""
