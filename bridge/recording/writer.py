"""Writing recordings: rosbag2 folders with MCAP storage, payload by payload.

:class:`RecordingWriter` wraps ``rosbags.rosbag2.Writer`` (metadata version 8,
storage plugin ``mcap``) and stores each payload **as received** (raw CDR
bytes, no re-encode) on the ROS 2 topic of its key (``lfh/r1/force`` ->
``/lfh/r1/force``). The result opens in Foxglove (the ``.mcap`` file), in
``ros2 bag info/play`` (the folder, Jazzy or later) and in any MCAP or
rosbag2 reader.

Only payloads that decode as their channel's type are stored
(:func:`decodes_as`: the CDR parser of the schema written in the file, the
one independent readers use); any client can put bytes on the bus, and a
standard reader's decode loop stops at the first payload that does not
decode. The others are counted per key (:attr:`RecordingWriter.undecodable`).
Every channel offers the QoS profile of the bus (:func:`bus_qos`, written
as ``ros2 bag`` writes ``offered_qos_profiles``). Chunks are compressed
with ``lz4`` (default), ``zstd`` or not at all (:data:`COMPRESSIONS`).

rosbags' MCAP writer keeps the open chunk in memory and closes it at 1 MiB,
which at 1 kHz is about 0.5 s of data: a killed recorder (SIGKILL, power
loss) loses the open chunk. :class:`RecordingWriter` therefore also closes
the chunk when it is older than ``flush_s`` (0.1 s by default) and flushes
the file to the OS, so a killed recorder loses at most ``flush_s`` plus the
payloads still queued (measured in ``tests/bridge/test_recording.py``). A
killed recorder leaves no ``metadata.yaml`` and no MCAP summary or footer;
:func:`bridge.recording.recover.recover` (``lfh record --recover DIR``)
rebuilds them, and :func:`bridge.recording.reader.read_messages` reads such
a file as it is.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from bridge import cdr
from bridge import messages as M
from lfh_casadi.errors import ValidationError

#: Default chunk age [s] after which the open MCAP chunk is written out.
DEFAULT_FLUSH_S = 0.1
#: rosbag2 metadata version written (ROS 2 Jazzy reads 8).
ROSBAG2_VERSION = 8
#: Chunk compressions offered (MCAP compression names; ``"none"`` stores chunks as they are).
COMPRESSIONS = ("none", "zstd", "lz4")
#: Default chunk compression: lz4. ``scripts/bench_record.py``: on 1 kHz samples
#: lz4 and zstd both cut the file to a third (0.35, 0.31) for a few µs per
#: message, but with 30 Hz camera frames zstd takes a quarter of a core and
#: leaves the writer thread little margin over the traffic; lz4 costs about
#: what no compression does. Every MCAP reader (Foxglove, ros2 bag, rosbags,
#: ``mcap``) decompresses both.
DEFAULT_COMPRESSION = "lz4"
#: ``rmw_time`` "infinite" as ``ros2 bag`` writes it (``INT64_MAX`` ns).
_INFINITE = (9223372036, 854775807)
#: The types whose canonical bytes :mod:`bridge.cdr` reads at fixed offsets.
_PAIR_TYPES = frozenset({M.Force.ros_type, M.VelocityCommand.ros_type})


def bus_qos() -> Any:
    """Return the QoS profile every channel offers, as ``ros2 bag record`` writes one.

    Zenoh delivers reliably and keeps nothing for late subscribers, so:
    reliability *reliable*, durability *volatile*, liveliness *automatic*,
    infinite deadline, lifespan and lease; history *unknown* and depth 0,
    as ``ros2 bag`` (metadata version 8) records every discovered publisher
    (DDS discovery does not carry them). ``ros2 bag play`` offers it again.
    """
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    inf = QosTime(*_INFINITE)
    return Qos(QosHistory.UNKNOWN, 0, QosReliability.RELIABLE, QosDurability.VOLATILE,
               inf, inf, QosLiveliness.AUTOMATIC, inf, False)


def decodes_as(ros_type: str, data: bytes | memoryview) -> bool:
    """Whether ``data`` is a CDR ``ros_type`` as the recording's schema defines it.

    The check an independent reader makes: rosbags' CDR parser of the
    type's definition (the schema :class:`RecordingWriter` writes), which
    refuses bytes it cannot parse and bytes left over. Canonical
    ``TwistStamped`` / ``WrenchStamped`` bytes pass by the fixed-offset
    reader of :mod:`bridge.cdr` (a third of the parser's time). Never raises.
    """
    if ros_type in _PAIR_TYPES and cdr.unpack_stamped_pair(data) is not None:
        return True
    try:
        M.typestore().deserialize_cdr(data, ros_type)
    except Exception:  # noqa: BLE001 - any failure of the parser means "does not decode"
        return False
    return True


def ros_topic(key: str) -> str:
    """Return the rosbag2 / ROS 2 topic of a bus key (``"/" + key``)."""
    return "/" + str(key).lstrip("/")


def lock_file(fh: Any) -> bool:
    """Take the exclusive advisory lock (``flock``) of an open file, without waiting.

    The writer holds it while the file is open; the kernel drops it when the
    process ends, SIGKILL included, so :func:`bridge.recording.recover`
    knows a recording whose writer still runs. Returns whether the lock was
    taken (``True`` where ``flock`` does not exist).
    """
    try:
        import fcntl
    except ImportError:   # no flock (Windows): no protection
        return True
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


def _flushing_writer_classes() -> tuple[type, Any]:
    """Rosbags' Writer with an MCAP storage that closes chunks by age (built once)."""
    global _CLASSES
    if _CLASSES is not None:
        return _CLASSES
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.storage_mcap import McapWriter

    class FlushingMcapWriter(McapWriter):
        """MCAP storage that can write out its open chunk on demand."""

        def set_compression(self, name: str) -> None:
            """Compress the chunks written from now on with ``name`` (see :data:`COMPRESSIONS`)."""
            if name == "zstd":
                self.compression, self.compressor = "zstd", _zstd_compress()
            elif name == "lz4":
                import lz4.frame

                self.compression, self.compressor = "lz4", lz4.frame.compress
            else:
                self.compression, self.compressor = "", _identity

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


def _identity(data: bytes) -> bytes:
    return data


def _zstd_compress() -> Any:
    """Return the one-shot zstd compressor (level 3), imported as rosbags does."""
    try:
        from compression import zstd  # Python >= 3.14
    except ImportError:
        from backports import zstd
    return zstd.compress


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
    compression
        Chunk compression, one of :data:`COMPRESSIONS`.
    check
        Store only payloads that decode as their type (:func:`decodes_as`);
        the others are counted in :attr:`undecodable`. ``False`` stores
        every payload (for bytes already checked).
    """

    def __init__(self, path: str | Path, flush_s: float = DEFAULT_FLUSH_S,
                 compression: str = DEFAULT_COMPRESSION, check: bool = True) -> None:
        if not (isinstance(flush_s, (int, float)) and 0 < flush_s <= 60):
            raise ValidationError("flush_s", f"expected a chunk age in (0, 60] s, got {flush_s!r}")
        if compression not in COMPRESSIONS:
            raise ValidationError("compression", f"expected one of {', '.join(COMPRESSIONS)}, "
                                                 f"got {compression!r}")
        self.path = Path(path)
        if self.path.exists():
            raise ValidationError("path", "exists already; a recording is never overwritten "
                                          "(choose a new folder)", str(self.path))
        writer_cls, mcap = _flushing_writer_classes()
        self.flush_s = float(flush_s)
        self.compression = compression
        self.check = bool(check)
        self._writer = writer_cls(self.path, version=ROSBAG2_VERSION, storage_plugin=mcap)
        self._connections: dict[str, Any] = {}
        self._qos = [bus_qos()]
        self._chunk_opened: float | None = None
        self.messages = 0
        self.bytes = 0
        self.chunks_flushed = 0
        #: payloads not stored because they do not decode as their type, by key
        self.undecodable: dict[str, int] = {}
        self._open = False

    @property
    def mcap_path(self) -> Path:
        """The MCAP file inside the folder."""
        return self.path / f"{self.path.name}.mcap"

    def open(self) -> RecordingWriter:
        """Create the folder and the MCAP file (locked while open: see :func:`lock_file`)."""
        self._writer.open()
        self._writer.storage.set_compression(self.compression)
        lock_file(self._writer.storage.bio)
        self._open = True
        return self

    def __enter__(self) -> RecordingWriter:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def write(self, key: str, ros_type: str, log_time_ns: int, data: bytes | memoryview) -> bool:
        """Store one raw CDR payload of ``ros_type`` received on ``key`` at ``log_time_ns``.

        Returns
        -------
        bool
            Whether it was stored: ``False`` for a payload that does not
            decode as ``ros_type`` (counted in :attr:`undecodable`).
        """
        if self.check and not decodes_as(ros_type, data):
            self.undecodable[key] = self.undecodable.get(key, 0) + 1
            return False
        conn = self._connections.get(key)
        if conn is None:
            conn = self._writer.add_connection(ros_topic(key), ros_type, typestore=M.typestore(),
                                               offered_qos_profiles=self._qos)
            self._connections[key] = conn
        self._writer.write(conn, int(log_time_ns), data)
        self.messages += 1
        self.bytes += len(data)
        if self._chunk_opened is None:
            self._chunk_opened = time.monotonic()
        return True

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
