"""Exceptions of the bus layer, under the project's root :class:`~lfh_casadi.errors.LfhError`.

Every error bridge raises on purpose is a :class:`BusError`. The two kinds
of bad data it meets are also a :class:`~lfh_casadi.errors.ValidationError`
(and so a :class:`ValueError`), with its ``field`` and ``source``, so a
caller may catch either the bus error or the input error:

* :class:`PayloadError`: message bytes that do not decode as their type
  (:class:`bridge.cdr.Reader`); the bus edge
  (:func:`bridge.decoding.safe_decode`) drops such a payload and counts it;
* :class:`RecordingError`: a recording that cannot be read (no such file,
  not MCAP, a corrupt record); :func:`bridge.recording.read_messages`
  stops at a corrupt record with a warning and keeps what came before.

A bad argument or setting (a speed, a path that exists already) stays a
plain :class:`~lfh_casadi.errors.ValidationError`.
"""

from __future__ import annotations

from lfh_casadi.errors import LfhError, ValidationError


class BusError(LfhError):
    """Root of the errors bridge raises on purpose (bus, messages, recordings)."""


class PayloadError(BusError, ValidationError):
    """A payload is not the canonical CDR bytes of its message type.

    Parameters
    ----------
    field
        What could not be read (e.g. ``"encapsulation header"``, ``"string"``).
    message
        What was found, what was expected, and the fix.
    source
        The key or message type the payload came with, if known.
    """


class RecordingError(BusError, ValidationError):
    """A recording (``.mcap`` file or rosbag2 folder) cannot be read, or not all of it.

    Parameters
    ----------
    field
        What is wrong (``"path"``, ``"chunk"``, ``"record"``).
    message
        What was found, what was expected, and the fix.
    source
        The file or folder.
    """
