"""Load a session from any supported file: .lfhs, the .npz layout, or a recording.

Readers register by file suffix in :data:`READERS`; ``.lfhs`` and ``.npz``
are read by :mod:`lfh_casadi.session.model`, recordings (``.mcap`` files and
rosbag2 folders with MCAP storage, truncated ones included) by
:mod:`bridge.recording` (the ``bus`` extra: rosbags). A folder is read by the
entry :data:`FOLDER`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from lfh_casadi.errors import ValidationError
from lfh_casadi.session import model as session_mod
from lfh_casadi.session.model import Session

#: the bundled example session (a seeded synthetic flight with edits)
EXAMPLE = Path(__file__).resolve().parents[1] / "data" / "example.lfhs"

#: READERS key of the reader for folders (rosbag2 recordings)
FOLDER = "<folder>"


def _recording(path: Path) -> Session:
    from bridge.recording import load_session  # rosbags only when a recording is read

    return load_session(path)


#: file suffix (or FOLDER) -> reader(path) -> Session
READERS: dict[str, Callable[[Path], Session]] = {
    ".lfhs": session_mod.load,
    ".npz": session_mod.load,
    ".mcap": _recording,
    FOLDER: _recording,
}


def load_any(path: str | Path) -> Session:
    """Read a session, choosing the reader by the file suffix."""
    path = Path(path)
    reader = READERS.get(FOLDER if path.is_dir() else path.suffix.lower())
    if reader is None:
        raise ValidationError("path", f"unknown session file type {path.suffix!r}; "
                              f"expected one of {sorted(READERS)}", str(path))
    return reader(path)
