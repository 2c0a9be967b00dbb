"""Sessions (the recorded samples of a flight), their file formats, edits and gains files.

:mod:`~lfh_casadi.session.model` holds :class:`Session` and the ``.npz`` /
``.lfhs`` formats (re-exported here: ``session.load(path)``,
``session.save(s, path)``); :mod:`~lfh_casadi.session.files` the edits and
gains TOML files.
"""

from lfh_casadi.session.model import (
    Annotations,
    Session,
    from_arrays,
    load,
    load_npz,
    save,
    save_npz,
    to_arrays,
)

__all__ = ["Annotations", "Session", "from_arrays", "load", "load_npz", "save", "save_npz",
           "to_arrays"]
