"""Camera frames of a recording, indexed for ``lfh annotate``.

:func:`load_frames` indexes the camera frames (``lfh/<robot>/image/<camera>``)
of a recording: one walk that skips the chunks whose message index says
where every message is (so a long flight's images are not read), frame
times put on the samples' loop time ``t`` through the shared log time, and
frames decoded only when shown (the last few cached) by
:class:`RecordedFrames`. :func:`frame_pixels` turns an image message into
the RGB array shown.
"""

from __future__ import annotations

import bisect
import logging
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from bridge import decoding as D
from bridge import messages as M
from bridge.errors import RecordingError
from bridge.recording.reader import (
    MSG_HEAD,
    OP_CHANNEL,
    OP_CHUNK,
    OP_MESSAGE,
    OP_MESSAGE_INDEX,
    OP_SCHEMA,
    RECORD_HEAD,
    U32,
    U64,
    ChannelTable,
    ReadReport,
    chunk_records,
    inflate,
    mcap_files,
    take,
    walk_file,
)
from lfh_casadi.errors import ValidationError

log = logging.getLogger(__name__)

#: encodings shown as they are (colour)
RGB_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8")
#: decoded frames a :class:`RecordedFrames` keeps (a few: stepping back and forth)
FRAME_CACHE = 8
_F64 = struct.Struct("<d")
#: a message record's head: opcode, length, channel id, sequence, log time, publish time
_REC_HEAD = struct.Struct("<BQHIQQ")


@dataclass(frozen=True)
class _Chunk:
    """A compressed chunk: where its records are in the file and how to inflate them."""

    pos: int
    size: int
    compression: str
    usize: int


#: where a message record is: (file index, position, chunk); the position is
#: in the file when chunk is None, else in the chunk's decompressed records
_Loc = tuple[int, int, "_Chunk | None"]


def _sample_t(payload: bytes) -> float | None:
    """Return the loop time ``t`` [s] of a CDR ``lfh_msgs/Sample`` without decoding the rest.

    Layout after the 4-byte CDR header: ``header.stamp`` (8 bytes),
    ``header.frame_id`` (uint32 length + bytes), padding to 8, float64 ``t``.
    """
    try:
        (n,) = U32.unpack_from(payload, 12)
        pos = 16 + n
        pos += -pos % 8
        pos += 4
        return float(_F64.unpack_from(payload, pos)[0])
    except struct.error:
        return None


class _FrameIndex:
    """One walk over a recording: where each camera frame is, and the sample clock.

    A chunk followed by its message index records (as rosbags writes them) is
    not read: the index says where each message is. A chunk without a
    complete index (the last one of a killed recording), a compressed chunk,
    or one that declares new channels is read and walked; with ``use_index``
    false every chunk is.
    """

    def __init__(self, report: ReadReport, use_index: bool = True) -> None:
        self.report = report
        self.use_index = use_index
        self.files: list[Path] = []
        #: image topic -> [(log time ns, location)] in file order
        self.images: dict[str, list[tuple[int, _Loc]]] = {}
        #: robot -> [(log time ns, loop time t)] of (some of) its samples
        self.clock: dict[str, list[tuple[int, float]]] = {}
        self.first_ns: int | None = None
        self._walk = ChannelTable(report)
        self.payloads = _Payloads(self.files)
        self._fi = 0

    @staticmethod
    def kind(topic: str) -> tuple[str, str, str] | None:
        """``("image", robot, camera)`` or ``("sample", robot, "")`` of a topic, else None."""
        parts = topic.lstrip("/").split("/")
        if len(parts) == 4 and parts[0] == "lfh" and parts[2] == "image":
            return "image", parts[1], parts[3]
        if len(parts) == 3 and parts[0] == "lfh" and parts[2] == "sample":
            return "sample", parts[1], ""
        return None

    def _seen(self, log_ns: int) -> None:
        if self.first_ns is None or log_ns < self.first_ns:
            self.first_ns = int(log_ns)

    def add(self, cid: int, log_ns: int, loc: _Loc, payload: bytes) -> None:
        """One message on channel ``cid`` at ``loc`` with its ``payload``."""
        self._seen(log_ns)
        ch = self._walk.channels.get(cid)
        if ch is None:
            self.report.orphans += 1
            return
        self.report.messages += 1
        kind = self.kind(ch[0])
        if kind is None:
            return
        if kind[0] == "image" and ch[1] == M.Image.ros_type:
            self.images.setdefault(ch[0], []).append((int(log_ns), loc))
        elif kind[0] == "sample":
            self._clock_point(kind[1], log_ns, payload)

    def _clock_point(self, robot: str, log_ns: int, payload: bytes | None) -> None:
        t = _sample_t(payload) if payload is not None else None
        if t is not None and np.isfinite(t):
            self.clock.setdefault(robot, []).append((int(log_ns), t))

    def walk_file(self, fi: int, file: Path) -> None:
        """Index one MCAP file (stops cleanly at a truncated record)."""
        self.files.append(file)
        self._fi = fi
        self._walk = ChannelTable(self.report)
        for _ in walk_file(file, self.report, self._visit):
            pass

    def _visit(self, fh: BinaryIO, op: int, start: int, length: int) -> None:
        if op == OP_CHUNK:
            self._chunk(fh, start, length)
        elif op == OP_MESSAGE:
            body = take(fh, length)
            cid, _, log_ns, _ = MSG_HEAD.unpack_from(body, 0)
            self.add(cid, log_ns, (self._fi, start - RECORD_HEAD, None), body[MSG_HEAD.size:])
        elif op in (OP_SCHEMA, OP_CHANNEL):
            self._walk.declare(op, take(fh, length))

    def _chunk(self, fh: BinaryIO, start: int, length: int) -> None:
        fixed = take(fh, 32)
        usize = U64.unpack_from(fixed, 16)[0]
        (clen,) = U32.unpack_from(fixed, 28)
        compression = take(fh, clen).decode()
        (rlen,) = U64.unpack_from(take(fh, 8), 0)
        rpos = fh.tell()
        if rpos + rlen > start + length:
            raise RecordingError("chunk", f"the chunk at byte {start} says its records are "
                                          f"{rlen} bytes, past its own end (a corrupt file: the "
                                          "rest of it is skipped)")
        fh.seek(start + length)
        index: dict[int, np.ndarray] = {}
        complete = False
        while True:   # the message index records that follow the chunk
            at = fh.tell()
            head = fh.read(RECORD_HEAD)
            if len(head) == RECORD_HEAD and head[0] == OP_MESSAGE_INDEX:
                (n,) = U64.unpack_from(head, 1)
                body = fh.read(n)
                if len(body) == n:
                    cid, nbytes = struct.unpack_from("<HI", body, 0)
                    index[cid] = np.frombuffer(body, "<u8", count=nbytes // 8,
                                               offset=6).reshape(-1, 2)
                    continue
            # a complete index is followed by a whole record head (the file goes on)
            complete = len(head) == RECORD_HEAD
            fh.seek(at)
            break
        after = fh.tell()
        if (self.use_index and complete and index and not compression
                and all(cid in self._walk.channels for cid in index)):
            for cid, pairs in index.items():
                kind = self.kind(self._walk.channels[cid][0])
                self._seen(int(pairs[:, 0].min(initial=2**63 - 1)))
                self.report.messages += len(pairs)
                if kind is None:
                    continue
                topic, ros_type = self._walk.channels[cid]
                if kind[0] == "image" and ros_type == M.Image.ros_type:
                    self.images.setdefault(topic, []).extend(
                        (int(ts), (self._fi, rpos + int(off), None)) for ts, off in pairs)
                elif kind[0] == "sample" and len(pairs):   # the chunk's first sample
                    loc = (self._fi, rpos + int(pairs[0, 1]), None)
                    self._clock_point(kind[1], int(pairs[0, 0]), self.payloads.read(loc, fh))
            return
        fh.seek(rpos)
        records = take(fh, rlen)
        chunk = None
        if compression:
            records = inflate(compression, records, usize, self.report)
            if records is None:
                fh.seek(after)
                return
            chunk = _Chunk(rpos, rlen, compression, usize)
        for op, i, body in chunk_records(records):
            if op == OP_MESSAGE:
                cid, _, log_ns, _ = MSG_HEAD.unpack_from(body, 0)
                pos = i if chunk is not None else rpos + i
                self.add(cid, log_ns, (self._fi, pos, chunk), body[MSG_HEAD.size:])
            elif op in (OP_SCHEMA, OP_CHANNEL):
                self._walk.declare(op, body)
        fh.seek(after)


def _payload_size(head: bytes) -> int | None:
    """Payload bytes of the message record starting with ``head``; None if it is none."""
    if len(head) < _REC_HEAD.size or head[0] != OP_MESSAGE:
        return None
    return U64.unpack_from(head, 1)[0] - MSG_HEAD.size


class _Payloads:
    """Reads message payloads by location; keeps the last inflated chunk."""

    def __init__(self, files: list[Path]) -> None:
        self.files = files
        self._inflated: tuple[tuple[int, int], bytes | None] | None = None

    def read(self, loc: _Loc, fh: BinaryIO | None = None) -> bytes | None:
        """Return the payload of the message record at ``loc`` (None if there is none)."""
        fi, pos, chunk = loc
        if chunk is None:
            if fh is None:
                with open(self.files[fi], "rb") as f:
                    return self.read(loc, f)
            back = fh.tell()
            try:
                fh.seek(pos)
                n = _payload_size(fh.read(_REC_HEAD.size))
                data = fh.read(n) if n is not None else b""
            finally:
                fh.seek(back)
        else:
            key = (fi, chunk.pos)
            if self._inflated is None or self._inflated[0] != key:
                with open(self.files[fi], "rb") as f:
                    f.seek(chunk.pos)
                    self._inflated = (key, inflate(chunk.compression, f.read(chunk.size),
                                                   chunk.usize))
            records = self._inflated[1]
            if records is None:
                return None
            n = _payload_size(records[pos:pos + _REC_HEAD.size])
            start = pos + _REC_HEAD.size
            data = bytes(records[start:start + n]) if n is not None else b""
        return data if n is not None and len(data) == n else None


def frame_pixels(image: M.Image, depth_max_m: float = 10.0, level_max: int = 255) -> np.ndarray:
    """Return an image as an RGB(A) uint8 array for display.

    Colour encodings are returned as RGB(A); a ``32FC1`` depth [m] is grey,
    white at 0 m and black at ``depth_max_m`` and beyond (and where there is
    no hit: non-finite or <= 0); other one-channel images are grey, black
    at 0 and white at ``level_max``.
    """
    arr = image.to_array()
    enc = image.encoding
    if enc in ("rgb8", "rgba8"):
        return arr
    if enc in ("bgr8", "bgra8"):
        return np.ascontiguousarray(arr[..., [2, 1, 0, 3][:arr.shape[2]]])
    if enc == "32FC1":
        d = np.asarray(arr, dtype=np.float64)
        ok = np.isfinite(d) & (d > 0)
        level = np.where(ok, 1.0 - np.clip(np.where(ok, d, 0.0) / depth_max_m, 0.0, 1.0), 0.0)
    else:
        level = np.clip(arr.astype(np.float64) / max(level_max, 1), 0.0, 1.0)
    grey = np.round(255.0 * level).astype(np.uint8)
    return np.repeat(grey[:, :, None], 3, axis=2)


class RecordedFrames:
    """The frames of one camera of a recording, looked up by time.

    A frame source for ``lfh annotate`` (:class:`~lfh_casadi.editor.view.AnnotateView`
    takes it as ``frames=``): calling it with a time ``t`` [s] returns the
    frame nearest in time as an RGB uint8 array (see :func:`frame_pixels`),
    or None if that frame cannot be decoded. Frames are decoded when asked
    for; the last :data:`FRAME_CACHE` are kept. Built by :func:`load_frames`.

    Attributes
    ----------
    robot, camera, encoding
        Whose camera, its name and its encoding (``rgb8``, ``32FC1``, ...).
    t
        (K,) frame times [s] in the time of the robot's samples (the session's
        ``t``), sorted.
    cameras
        Every camera of the robot in the recording: name -> encoding.
    truncated
        The recording was cut (killed recorder); ``t`` ends at the cut.
    depth_max_m, level_max
        Display scale of depth / one-channel images (from the first frame).
    decoded
        Frames decoded so far (cache misses).
    """

    def __init__(self, payloads: _Payloads, locs: list[_Loc], t: np.ndarray, robot: str,
                 camera: str, first: M.Image, cameras: dict[str, str],
                 truncated: bool = False, source: str | None = None) -> None:
        self._payloads = payloads
        self._locs = locs
        self.t = np.asarray(t, dtype=float)
        self._t_list = self.t.tolist()
        self.robot, self.camera, self.encoding = robot, camera, first.encoding
        self.cameras = dict(cameras)
        self.truncated = truncated
        self.source = source
        self.depth_max_m = 10.0
        self.level_max = 255
        if first.encoding == "32FC1":
            d = first.to_array()
            d = d[np.isfinite(d) & (d > 0)]
            self.depth_max_m = float(np.percentile(d, 99)) if d.size else 10.0
            self.depth_max_m = max(self.depth_max_m, 1e-3)
        elif first.encoding in ("mono16", "16UC1"):
            self.level_max = max(int(first.to_array().max(initial=0)), 1)
        self.decoded = 0
        self._cache: dict[int, np.ndarray | None] = {}

    def __len__(self) -> int:
        return len(self._t_list)

    def __repr__(self) -> str:
        return (f"RecordedFrames({self.source!r}, robot={self.robot!r}, camera={self.camera!r}, "
                f"{self.encoding}, {len(self)} frames)")

    def index(self, t: float) -> int:
        """Index of the frame nearest in time to ``t`` [s] (ties: the earlier one)."""
        ts = self._t_list
        k = bisect.bisect_left(ts, float(t))
        if k == 0:
            return 0
        if k == len(ts):
            return k - 1
        return k if ts[k] - t < t - ts[k - 1] else k - 1

    def image(self, k: int) -> np.ndarray | None:
        """Frame ``k`` as an RGB uint8 array (None if its payload does not decode)."""
        if k in self._cache:
            img = self._cache.pop(k)
            self._cache[k] = img     # most recent last
            return img
        self.decoded += 1
        data = self._payloads.read(self._locs[k])
        msg = D.safe_decode(M.Image.ros_type, data) if data is not None else None
        img = None
        if msg is not None:
            try:
                img = frame_pixels(msg, self.depth_max_m, self.level_max)
                img.flags.writeable = False
            except (ValidationError, ValueError) as exc:
                log.warning("%s: frame %d of camera %s: %s", self.source, k, self.camera, exc)
        else:
            log.warning("%s: frame %d of camera %s does not decode", self.source, k, self.camera)
        self._cache[k] = img
        while len(self._cache) > FRAME_CACHE:
            del self._cache[next(iter(self._cache))]
        return img

    def __call__(self, t: float) -> np.ndarray | None:
        """Return the frame nearest in time to ``t`` [s] (see :meth:`image`)."""
        return self.image(self.index(t))


def _session_times(log_ns: np.ndarray, clock: list[tuple[int, float]], first_ns: int) -> np.ndarray:
    """Log times [ns] -> the samples' loop time [s] (interpolated between samples).

    Outside the samples, the nearest sample's offset is kept; without samples
    the time is counted from the recording's first message.
    """
    if not clock:
        return (log_ns - first_ns) * 1e-9
    pts = sorted(clock)
    ref = pts[0][0]   # ns since the epoch do not fit a float64's 53 bits: subtract first
    x = (log_ns - ref).astype(np.float64)
    keep, last = [], -np.inf
    for ns, t in pts:            # increasing loop time only (as sessions keep)
        if t > last:
            keep.append((ns - ref, t))
            last = t
    ns = np.array([p[0] for p in keep], dtype=np.float64)
    tt = np.array([p[1] for p in keep])
    out = np.interp(x, ns, tt)
    lo, hi = x < ns[0], x > ns[-1]
    out[lo] = tt[0] + (x[lo] - ns[0]) * 1e-9
    out[hi] = tt[-1] + (x[hi] - ns[-1]) * 1e-9
    return out


def load_frames(path: str | Path, camera: str | None = None,
                robot: str | None = None) -> RecordedFrames | None:
    """Return the camera frames of a recording (``.mcap`` file or rosbag2 folder), cut or not.

    Indexes the ``lfh/<robot>/image/<camera>`` messages (nothing is decoded
    but the first frame of each camera) and maps their log times onto the
    loop time ``t`` of the robot's samples, so the frames line up with
    :func:`load_session`'s session.

    Parameters
    ----------
    path
        The recording.
    camera
        Camera name (``rgb``, ``depth``, ...); default: the first camera with
        a colour encoding (:data:`RGB_ENCODINGS`), else the first ``32FC1``
        depth camera (shown grey), else the first camera.
    robot
        Robot id; default: the robot of the samples, else the only robot
        with images.

    Returns
    -------
    RecordedFrames or None
        None when the recording holds no camera images and no ``camera`` was
        named.

    Raises
    ------
    ValidationError
        ``camera`` is not in the recording (the message lists the cameras
        found), or ``robot`` is ambiguous.
    RecordingError
        No such recording, not MCAP, or the chosen camera's first frame does
        not decode (a :class:`ValidationError` too).
    """
    files = mcap_files(path)
    for use_index in (True, False):
        report = ReadReport()
        idx = _FrameIndex(report, use_index)
        for fi, file in enumerate(files):
            idx.walk_file(fi, file)
        # a channel declared in a chunk that was skipped (not a rosbags writer): read it all
        if not report.orphans:
            break
    if report.truncated:
        log.warning("%s: the recording is truncated (killed recorder?); frames up to the cut",
                    path)
    by_robot: dict[str, dict[str, list[tuple[int, _Loc]]]] = {}
    for topic, items in idx.images.items():
        _, rob, cam = idx.kind(topic)
        by_robot.setdefault(rob, {})[cam] = items
    if robot is None:
        if len(idx.clock) == 1:
            robot = next(iter(idx.clock))
        elif len(by_robot) == 1:
            robot = next(iter(by_robot))
        elif len(by_robot) > 1:
            raise ValidationError("robot", f"the recording holds images of {sorted(by_robot)}; "
                                           "choose one", str(path))
    cams = by_robot.get(robot or "", {})
    firsts: dict[str, M.Image | None] = {}
    for name, items in cams.items():
        data = idx.payloads.read(items[0][1])
        firsts[name] = D.safe_decode(M.Image.ros_type, data) if data is not None else None
    found = {name: (img.encoding if img is not None else "?") for name, img in firsts.items()}
    listing = ", ".join(f"{n} ({e})" for n, e in found.items()) or "none"
    if camera is None:
        if not cams:
            return None
        for want in (lambda e: e in RGB_ENCODINGS, lambda e: e == "32FC1", lambda e: e != "?"):
            camera = next((n for n, e in found.items() if want(e)), None)
            if camera is not None:
                break
        if camera is None:
            raise RecordingError("image", f"no camera's first frame decodes (cameras: "
                                          f"{listing}); name one with camera=NAME", str(path))
    elif camera not in cams:
        raise ValidationError("camera", f"no camera {camera!r} in the recording"
                                        f"{f' of robot {robot!r}' if robot else ''}; cameras "
                                        f"found: {listing}", str(path))
    first = firsts[camera]
    if first is None:
        raise RecordingError("camera", f"the first frame of camera {camera!r} does not decode; "
                                       f"choose another camera (cameras: {listing})", str(path))
    items = cams[camera]
    log_ns = np.array([ns for ns, _ in items], dtype=np.int64)
    order = np.argsort(log_ns, kind="stable")
    t = _session_times(log_ns[order], idx.clock.get(robot or "", []), idx.first_ns or 0)
    locs = [items[k][1] for k in order]
    return RecordedFrames(idx.payloads, locs, t, robot or "", camera, first, found,
                          truncated=report.truncated, source=str(path))
