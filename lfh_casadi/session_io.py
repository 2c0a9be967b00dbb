"""Load a session from any supported file: .lfhs, the .npz layout, or a recording.

Readers register by file suffix in :data:`READERS`; ``.lfhs`` and ``.npz``
are read by :mod:`lfh_casadi.session`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from . import session as session_mod
from .errors import ValidationError
from .session import Session

#: file suffix -> reader(path) -> Session
READERS: dict[str, Callable[[Path], Session]] = {
    ".lfhs": session_mod.load,
    ".npz": session_mod.load,
}


def load_any(path: str | Path) -> Session:
    """Read a session, choosing the reader by the file suffix."""
    path = Path(path)
    reader = READERS.get(path.suffix.lower())
    if reader is None:
        raise ValidationError("path", f"unknown session file type {path.suffix!r}; "
                              f"expected one of {sorted(READERS)}", str(path))
    return reader(path)
