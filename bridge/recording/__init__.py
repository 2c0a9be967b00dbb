"""Recordings: rosbag2 folders with MCAP storage, written and read back.

One module per job, all names re-exported here (``from bridge import
recording as R``):

* :mod:`~bridge.recording.writer`: :class:`RecordingWriter`, the flushing
  MCAP writer the recorder node uses (raw CDR payloads on the ROS 2 topic of
  each key, only those that decode as their type (:func:`decodes_as`),
  chunks compressed (:data:`COMPRESSIONS`), the bus QoS (:func:`bus_qos`),
  rosbag2 metadata; a killed recorder loses at most ``flush_s``);
* :mod:`~bridge.recording.reader`: :func:`read_messages`, the tolerant
  non-seeking reader (intact and truncated recordings read the same way,
  up to the cut), :func:`mcap_files`, :class:`ReadReport`;
* :mod:`~bridge.recording.recover`: :func:`recover` (``lfh record
  --recover``), the summary, footer and ``metadata.yaml`` of a cut
  recording rebuilt so any reader opens it; :func:`needs_recovery`;
* :mod:`~bridge.recording.sessions`: :func:`load_session`, the haptic-loop
  samples as a :class:`~lfh_casadi.session.model.Session` (``lfh fit
  RECORDING`` through :data:`lfh_casadi.cli.inputs.READERS`);
* :mod:`~bridge.recording.frames`: :func:`load_frames`, the camera frames
  indexed for ``lfh annotate`` (decoded when shown).

A recording that cannot be read raises :class:`bridge.errors.RecordingError`
(also a :class:`~lfh_casadi.errors.ValidationError`).

Examples
--------
>>> with RecordingWriter("flight1") as rec:                          # doctest: +SKIP
...     rec.write("lfh/r1/force", "geometry_msgs/msg/WrenchStamped", t_ns, payload)
>>> session = load_session("flight1")                                # doctest: +SKIP
>>> frames = load_frames("flight1")          # RecordedFrames or None   # doctest: +SKIP
>>> frames(session.t[100]).shape                                     # doctest: +SKIP
(480, 640, 3)
"""

from bridge.recording.frames import (
    FRAME_CACHE,
    RGB_ENCODINGS,
    RecordedFrames,
    frame_pixels,
    load_frames,
)
from bridge.recording.reader import (
    MCAP_MAGIC,
    ReadReport,
    RecordedMessage,
    mcap_files,
    read_messages,
)
from bridge.recording.recover import RecoveryReport, is_complete, needs_recovery, recover
from bridge.recording.sessions import load_session, samples, session_from_samples
from bridge.recording.writer import (
    COMPRESSIONS,
    DEFAULT_COMPRESSION,
    DEFAULT_FLUSH_S,
    ROSBAG2_VERSION,
    RecordingWriter,
    bus_qos,
    decodes_as,
    ros_topic,
)

__all__ = [
    "COMPRESSIONS",
    "DEFAULT_COMPRESSION",
    "DEFAULT_FLUSH_S",
    "FRAME_CACHE",
    "MCAP_MAGIC",
    "RGB_ENCODINGS",
    "ROSBAG2_VERSION",
    "ReadReport",
    "RecordedFrames",
    "RecordedMessage",
    "RecordingWriter",
    "RecoveryReport",
    "frame_pixels",
    "is_complete",
    "load_frames",
    "bus_qos",
    "decodes_as",
    "load_session",
    "mcap_files",
    "needs_recovery",
    "read_messages",
    "recover",
    "ros_topic",
    "samples",
    "session_from_samples",
]
