"""The project's exceptions: one root, specific subclasses with fields."""

from __future__ import annotations


class LfhError(Exception):
    """Root of every error lfh_casadi raises on purpose."""


class ValidationError(LfhError, ValueError):
    """Input data (a file, a message, an argument) is not what was expected.

    Parameters
    ----------
    field
        The key, field or argument that is wrong (e.g. ``"grad_h"``).
    message
        What was received, what was expected, and how to fix it.
    source
        Where the data came from (a file name), if known.
    """

    def __init__(self, field: str, message: str, source: str | None = None) -> None:
        self.field = field
        self.source = source
        where = f"{source}: " if source else ""
        super().__init__(f"{where}{field}: {message}")


class SolverError(LfhError, RuntimeError):
    """A numerical solver failed in a way the caller must know about."""


class CompilerUnavailable(LfhError, RuntimeError):
    """No working C compiler was found for generated code."""
