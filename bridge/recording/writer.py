"""Writing recordings: rosbag2 folders with MCAP storage, payload by payload.

:class:`RecordingWriter` wraps ``rosbags.rosbag2.Writer`` (metadata version 8,
storage plugin ``mcap``) and stores each payload **as received** (raw CDR
bytes, no decode / re-encode) on the ROS 2 topic of its key
(``lfh/r1/force`` -> ``/lfh/r1/force``). The result opens in Foxglove (the
``.mcap`` file) and in ``ros2 bag info/play`` (the folder, Jazzy or later).

rosbags' MCAP writer keeps the open chunk in memory and closes it at 1 MiB,
which at 1 kHz is about 0.5 s of data: a killed recorder (SIGKILL, power
loss) loses the open chunk. :class:`RecordingWriter` therefore also closes
the chunk when it is older than ``flush_s`` (0.1 s by default) and flushes
the file to the OS, so a killed recorder loses at most ``flush_s`` plus the
payloads still queued (measured in ``tests/bridge/test_recording.py``). A
killed recorder leaves no ``metadata.yaml`` and no MCAP summary or footer;
``ros2 bag reindex`` rebuilds the metadata, and
:func:`bridge.recording.reader.read_messages` reads such a file as it is.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from bridge import messages as M
from lfh_casadi.errors import ValidationError

#: Default chunk age [s] after which the open MCAP chunk is written out.
DEFAULT_FLUSH_S = 0.1
#: rosbag2 metadata version written (ROS 2 Jazzy reads 8).
ROSBAG2_VERSION = 8


def ros_topic(key: str) -> str:
    """Return the rosbag2 / ROS 2 topic of a bus key (``"/" + key``)."""
    return "/" + str(key).lstrip("/")


def _flushing_writer_classes() -> tuple[type, Any]:
    """Rosbags' Writer with an MCAP storage that closes chunks by age (built once)."""
    global _CLASSES
    if _CLASSES is not None:
        return _CLASSES
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.storage_mcap import McapWriter

    class FlushingMcapWriter(McapWriter):
        """MCAP storage that can write out its open chunk on demand."""

        def flush(self) -> bool:
            """Close the open chunk (if it holds messages) and flush the file.

            Returns
            -------
            bool
                Whether a chunk was written.
            """
            if not self.chunk.msgs:
                return False
            self.close_chunk()
            self.bio.flush()
            return True

        def chunk_start_ns(self) -> int:
            """Log time of the first message in the open chunk (max int if empty)."""
            return int(self.chunk.message_start_time)

    class Rosbag2Writer(Writer):
        """rosbags' rosbag2 Writer using :class:`FlushingMcapWriter` for MCAP."""

        STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: FlushingMcapWriter}

    _CLASSES = (Rosbag2Writer, StoragePlugin.MCAP)
    return _CLASSES


_CLASSES: tuple[type, Any] | None = None


class RecordingWriter:
    """A rosbag2 folder with MCAP storage, written payload by payload.

    Not thread-safe: one thread writes (the recorder's writer thread).

    Parameters
    ----------
    path
        The rosbag2 folder to create (must not exist); the MCAP file is
        ``path/<name>.mcap``.
    flush_s
        Write out the open chunk once it is this old [s] (also checked by
        :meth:`flush_due` between payloads). A killed writer loses at most
        about this much.
    """

    def __init__(self, path: str | Path, flush_s: float = DEFAULT_FLUSH_S) -> None:
        if not (isinstance(flush_s, (int, float)) and 0 < flush_s <= 60):
            raise ValidationError("flush_s", f"expected a chunk age in (0, 60] s, got {flush_s!r}")
        self.path = Path(path)
        if self.path.exists():
            raise ValidationError("path", "exists already; a recording is never overwritten "
                                          "(choose a new folder)", str(self.path))
        writer_cls, mcap = _flushing_writer_classes()
        self.flush_s = float(flush_s)
        self._writer = writer_cls(self.path, version=ROSBAG2_VERSION, storage_plugin=mcap)
        self._connections: dict[str, Any] = {}
        self._chunk_opened: float | None = None
        self.messages = 0
        self.bytes = 0
        self.chunks_flushed = 0
        self._open = False

    @property
    def mcap_path(self) -> Path:
        """The MCAP file inside the folder."""
        return self.path / f"{self.path.name}.mcap"

    def open(self) -> RecordingWriter:
        """Create the folder and the MCAP file."""
        self._writer.open()
        self._open = True
        return self

    def __enter__(self) -> RecordingWriter:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def write(self, key: str, ros_type: str, log_time_ns: int, data: bytes | memoryview) -> None:
        """Store one raw CDR payload of ``ros_type`` received on ``key`` at ``log_time_ns``."""
        conn = self._connections.get(key)
        if conn is None:
            conn = self._writer.add_connection(ros_topic(key), ros_type,
                                               typestore=M.typestore())
            self._connections[key] = conn
        self._writer.write(conn, int(log_time_ns), data)
        self.messages += 1
        self.bytes += len(data)
        if self._chunk_opened is None:
            self._chunk_opened = time.monotonic()

    def flush_due(self, now: float | None = None) -> bool:
        """Write out the open chunk if it is older than ``flush_s``; whether it did."""
        if self._chunk_opened is None:
            return False
        now = time.monotonic() if now is None else now
        if now - self._chunk_opened < self.flush_s:
            return False
        return self.flush()

    def flush(self) -> bool:
        """Write out the open chunk now and flush the file to the OS."""
        storage = self._writer.storage
        self._chunk_opened = None
        if storage is None:
            return False
        done = storage.flush()
        self.chunks_flushed += int(done)
        return done

    def close(self) -> None:
        """Write the MCAP summary and footer and ``metadata.yaml``."""
        if self._open:
            self._open = False
            self._writer.close()
