"""Recordings open in independent readers: rosbags' AnyReader and ``mcap`` + ``mcap-ros2-support``.

Every check here reads with those two libraries (never the project's reader
as the judge): a recording with garbage payloads mixed in, one per
compression, and one cut by SIGKILL then recovered by ``lfh record
--recover`` all decode message by message in both.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("mcap_ros2")

from bridge import messages as M  # noqa: E402
from bridge import recording as R  # noqa: E402
from bridge.keys import Keys  # noqa: E402
from tests.bridge.test_recording import sample  # noqa: E402
from tests.support import REPO_ROOT  # noqa: E402
from tests.support.net import loopback_endpoint, wait_until  # noqa: E402

KEYS = Keys("r1")


def anyreader_messages(folder) -> list[tuple[str, int, object]]:
    """(topic, log time, decoded message) of every message, by rosbags' AnyReader.

    AnyReader builds its own typestore from the definitions in the file (the
    ROS 2 Jazzy store only supplies what the file does not define).
    """
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    out = []
    with AnyReader([folder], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, t, raw in reader.messages(connections=reader.connections):
            out.append((conn.topic, t, reader.deserialize(raw, conn.msgtype)))
    return out


def mcap_messages(folder) -> list[tuple[str, int, object]]:
    """(topic, log time, decoded message) of every message, by ``mcap`` + ``mcap_ros2``."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    (path,) = sorted(folder.glob("*.mcap"))
    out = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None, "no summary"
        for _schema, channel, message, decoded in reader.iter_decoded_messages(
                log_time_order=False):
            out.append((channel.topic, message.log_time, decoded))
        assert summary.statistics.message_count == len(out)
    return out


def garbage_payloads() -> list[tuple[str, bytes]]:
    """Payloads any client could put on the sample and force keys, none of them a valid message."""
    good = M.encode(sample(7))
    force = M.encode(M.Force([1.0, 2.0, 3.0]))
    return [
        (KEYS.sample.key, b""),
        (KEYS.sample.key, b"\x00\x01\x00\x00"),
        (KEYS.sample.key, os.urandom(600)),
        (KEYS.sample.key, good[:-9]),                 # cut inside the last field
        (KEYS.sample.key, good[:-8]),                 # a Sample without f_max (the v1 layout)
        (KEYS.sample.key, good + bytes(16)),          # bytes left over
        (KEYS.sample.key, force),                     # another type on the key
        (KEYS.force.key, force[:40]),
        (KEYS.force.key, good),
        (KEYS.force.key, b"\x00\x01\x00\x00" + b"\xff" * 60),   # a string length past the end
    ]


def test_garbage_payloads_are_not_stored_and_the_recording_decodes_fully_in_both_readers(
        tmp_path) -> None:
    garbage = garbage_payloads()
    written, t = [], 1_000
    with R.RecordingWriter(tmp_path / "bag") as w:
        for j in range(40):
            t += 1
            data = M.encode(sample(j))
            assert w.write(KEYS.sample.key, M.Sample.ros_type, t, data)
            written.append((KEYS.sample.key, t))
            if j % 4 == 0:
                key, bad = garbage[(j // 4) % len(garbage)]
                ros_type = M.Sample.ros_type if key == KEYS.sample.key else M.Force.ros_type
                t += 1
                assert not w.write(key, ros_type, t, bad)
                t += 1
                assert w.write(KEYS.force.key, M.Force.ros_type, t,
                               M.encode(M.Force([j, 0.0, 0.0])))
                written.append((KEYS.force.key, t))
            if j % 16 == 15:
                w.flush()
    assert sum(w.undecodable.values()) == 10
    assert w.undecodable == {KEYS.sample.key: 7, KEYS.force.key: 3}
    for read in (anyreader_messages, mcap_messages):
        got = read(tmp_path / "bag")
        assert [(topic.lstrip("/"), t) for topic, t, _ in got] == written, read.__name__
        seqs = [m.seq for topic, _, m in got if topic == "/" + KEYS.sample.key]
        assert seqs == list(range(40)), read.__name__
        fx = [m.wrench.force.x for topic, _, m in got if topic == "/" + KEYS.force.key]
        assert fx == [float(j) for j in range(0, 40, 4)], read.__name__


def test_a_valid_but_unusual_payload_is_kept(tmp_path) -> None:
    """Non-finite numbers and non-canonical padding decode as the type: stored, not judged."""
    force = M.encode(M.Force([1.0, 2.0, 3.0]))
    nan = bytearray(force)
    nan[-48:-40] = np.float64(np.nan).tobytes()
    with R.RecordingWriter(tmp_path / "bag") as w:
        assert w.write(KEYS.force.key, M.Force.ros_type, 1, bytes(nan))
    ((_, _, m),) = mcap_messages(tmp_path / "bag")
    assert np.isnan(m.wrench.force.x) and m.wrench.force.y == 2.0


@pytest.mark.parametrize("compression", R.COMPRESSIONS)
def test_each_compression_round_trips_in_both_readers(tmp_path, compression) -> None:
    image = M.Image.from_array(np.arange(48, dtype=np.uint8).reshape(4, 4, 3), "rgb8")
    sent = [(KEYS.sample.key, M.Sample.ros_type, M.encode(sample(j))) for j in range(300)]
    sent.insert(150, (KEYS.image("front").key, M.Image.ros_type, M.encode(image)))
    with R.RecordingWriter(tmp_path / "bag", compression=compression) as w:
        for i, (key, typ, data) in enumerate(sent):
            w.write(key, typ, 10 + i, data)
            if i % 100 == 99:
                w.flush()
    from mcap.reader import make_reader

    with open(w.mcap_path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) >= 3
    assert {c.compression for c in chunks} == {"" if compression == "none" else compression}
    for read in (anyreader_messages, mcap_messages):
        got = read(tmp_path / "bag")
        assert len(got) == len(sent), read.__name__
        seqs = [m.seq for topic, _, m in got if topic == "/" + KEYS.sample.key]
        assert seqs == list(range(300))
        (img,) = [m for topic, _, m in got if topic.startswith("/lfh/r1/image/")]
        assert bytes(img.data) == image.to_array().tobytes()
    # and the project's own reader (lfh fit, lfh annotate) reads every compression
    assert len(list(R.read_messages(tmp_path / "bag"))) == len(sent)


def test_frames_and_samples_load_the_same_from_every_compression(tmp_path) -> None:
    """The frame index (lfh annotate) and the session (lfh fit) read compressed chunks."""
    loaded = {}
    for compression in R.COMPRESSIONS:
        folder = tmp_path / compression
        with R.RecordingWriter(folder, compression=compression) as w:
            for j in range(200):
                w.write(KEYS.sample.key, M.Sample.ros_type, 10_000 + j * 1_000_000,
                        M.encode(sample(j)))
                if j % 20 == 5:
                    img = np.full((6, 8, 3), j, dtype=np.uint8)
                    w.write(KEYS.image("rgb").key, M.Image.ros_type, 10_000 + j * 1_000_000,
                            M.encode(M.Image.from_array(img, "rgb8")))
                if j % 50 == 49:
                    w.flush()
        frames = R.load_frames(folder)
        loaded[compression] = (R.load_session(folder).t, frames.t,
                               [frames(t)[0, 0, 0] for t in frames.t])
    assert loaded["none"][2] == list(range(5, 200, 20))
    for compression in ("zstd", "lz4"):
        for a, b in zip(loaded[compression], loaded["none"], strict=True):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_metadata_yaml_carries_the_qos_profiles_as_ros2_bag_writes_them(tmp_path) -> None:
    from ruamel.yaml import YAML

    with R.RecordingWriter(tmp_path / "bag") as w:
        w.write(KEYS.force.key, M.Force.ros_type, 5, M.encode(M.Force([0.0, 0.0, 0.0])))
    info = YAML(typ="safe").load((tmp_path / "bag" / "metadata.yaml").read_text())
    (topic,) = info["rosbag2_bagfile_information"]["topics_with_message_count"]
    # version 8: offered_qos_profiles is a YAML document in a string
    (qos,) = YAML(typ="safe").load(topic["topic_metadata"]["offered_qos_profiles"])
    inf = {"sec": 9223372036, "nsec": 854775807}
    assert qos == {"history": 3, "depth": 0, "reliability": 1, "durability": 2,
                   "deadline": inf, "lifespan": inf, "liveliness": 1,
                   "liveliness_lease_duration": inf, "avoid_ros_namespace_conventions": False}
    # the same profile in the MCAP channel's metadata (what ros2 bag's MCAP plugin reads)
    from mcap.reader import make_reader

    with open(w.mcap_path, "rb") as f:
        (channel,) = make_reader(f).get_summary().channels.values()
    assert YAML(typ="safe").load(channel.metadata["offered_qos_profiles"]) == [qos]


def _lfh_record(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "lfh_casadi.cli.record", *args],
                            cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


@pytest.mark.timeout(120)
def test_a_recorder_killed_mid_write_then_recovered_decodes_fully_in_both_readers(
        tmp_path) -> None:
    """``lfh record`` SIGKILLed under 1 kHz of samples; ``lfh record --recover``; both readers.

    Every message decodes; the count is at least what the recorder's status
    said it had written 0.5 s before the kill (the flush window is 0.1 s)
    and the samples lost are only the last ones sent (no gap).
    """
    pytest.importorskip("zenoh")
    import zenoh

    from bridge.config import BusSettings, open_session

    path = tmp_path / "flight"
    ep = loopback_endpoint()
    statuses: list[tuple[float, M.Status]] = []
    sent_at: list[int] = []          # wall time [ns] each sample was put, by seq
    stop = threading.Event()
    with open_session(BusSettings(listen=[ep])) as s:
        s.declare_subscriber(KEYS.status("recorder").key, lambda smp: statuses.append(
            (time.monotonic(), M.decode_status(smp.payload.to_bytes()))))
        pub = s.declare_publisher(KEYS.sample.key,
                                  congestion_control=zenoh.CongestionControl.BLOCK)
        garbage = s.declare_publisher(KEYS.sample.key,
                                      congestion_control=zenoh.CongestionControl.BLOCK)

        def send() -> None:      # 1 kHz of samples, a garbage payload every 100
            t_next = time.monotonic()
            while not stop.is_set():
                j = len(sent_at)
                sent_at.append(time.time_ns())
                pub.put(M.encode(sample(j)))
                if j % 100 == 50:
                    garbage.put(os.urandom(300))
                t_next += 1e-3
                time.sleep(max(0.0, t_next - time.monotonic()))

        proc = _lfh_record(str(path), "--robot", "r1", "--connect", ep, "--flush", "0.1")
        sender = threading.Thread(target=send, daemon=True)
        try:
            assert wait_until(lambda: any(st.counters.get("written", 0) > 0
                                          for _, st in statuses), 60.0, 0.05), \
                proc.stderr.read1().decode() if proc.poll() is not None else "no status"
            sender.start()
            n0 = len(statuses)
            assert wait_until(lambda: len(statuses) >= n0 + 3, 30.0, 0.05)   # 2-3 s recorded
            t_status, last = statuses[-1]
            time.sleep(max(0.0, t_status + 0.5 - time.monotonic()))
            t_kill = time.time_ns()
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(10)
        finally:
            stop.set()
            if proc.poll() is None:
                proc.kill()
            if sender.is_alive():
                sender.join(5)
    written_before = last.counters["written"]
    assert last.counters["dropped/lfh/r1/sample/undecodable"] >= 1, last.counters
    assert not (path / "metadata.yaml").exists()

    done = subprocess.run([sys.executable, "-m", "lfh_casadi.cli.record", "--recover", str(path)],
                          cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and "recovered" in done.stderr, done.stderr
    assert sorted(p.name for p in path.iterdir()) == ["flight.mcap", "flight.mcap.cut",
                                                       "metadata.yaml"]
    counts = []
    for read in (anyreader_messages, mcap_messages):
        got = read(path)
        counts.append(len(got))
        seqs = [m.seq for topic, _, m in got if topic == "/" + KEYS.sample.key]
        assert seqs == list(range(len(seqs))), f"{read.__name__}: a gap in the samples"
        lost_s = (t_kill - sent_at[seqs[-1]]) * 1e-9
        assert lost_s <= 0.5, f"{read.__name__}: lost the last {lost_s:.3f} s"
    assert counts[0] == counts[1]
    # what the status said was written is there; besides the samples sent, only the statuses
    assert written_before <= counts[0] <= len(sent_at) + len(statuses) + 2

    again = subprocess.run([sys.executable, "-m", "lfh_casadi.cli.record", "--recover",
                            str(path)], cwd=REPO_ROOT, capture_output=True, text=True,
                           timeout=60)
    assert again.returncode == 0 and "nothing to do" in again.stderr, again.stderr
    assert len(anyreader_messages(path)) == counts[0]


def _recording(folder, n: int = 50, per_chunk: int = 10, check: bool = True,
               extra: list[tuple[int, str, bytes]] = ()) -> R.RecordingWriter:
    """Return a closed recording of ``n`` samples (a chunk every ``per_chunk``), ``extra`` in."""
    with R.RecordingWriter(folder, flush_s=60.0, check=check) as w:
        for j in range(n):
            w.write(KEYS.sample.key, M.Sample.ros_type, 100 + j, M.encode(sample(j)))
            for i, key, data in extra:
                if i == j:
                    w.write(key, M.Sample.ros_type, 100 + j, data)
            if j % per_chunk == per_chunk - 1:
                w.flush()
    return w


def _cut_copy(src: R.RecordingWriter, folder, size: int):
    """A folder holding the first ``size`` bytes of ``src``'s MCAP file (no metadata.yaml)."""
    folder.mkdir()
    (folder / f"{folder.name}.mcap").write_bytes(src.mcap_path.read_bytes()[:size])
    return folder


def test_recover_leaves_a_clean_recording_as_it_is(tmp_path) -> None:
    w = _recording(tmp_path / "bag")
    before = {p.name: p.read_bytes() for p in (tmp_path / "bag").iterdir()}
    assert not R.needs_recovery(tmp_path / "bag")
    report = R.recover(tmp_path / "bag")
    assert not report.needed and "nothing to do" in report.summary()
    assert {p.name: p.read_bytes() for p in (tmp_path / "bag").iterdir()} == before
    assert R.is_complete(w.mcap_path)


@pytest.mark.parametrize("where", ["in a chunk", "in a message index", "in the summary",
                                   "in the footer", "after the header"])
def test_a_cut_recording_recovers_every_whole_chunk_before_the_cut(tmp_path, where) -> None:
    from mcap.reader import make_reader

    w = _recording(tmp_path / "bag")
    with open(w.mcap_path, "rb") as f:
        summary = make_reader(f).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) == 5
    size = w.mcap_path.stat().st_size
    c = chunks[2]
    cut = {"in a chunk": c.chunk_start_offset + c.chunk_length // 2,
           "in a message index": c.chunk_start_offset + c.chunk_length + 5,
           "in the summary": (chunks[-1].chunk_start_offset + chunks[-1].chunk_length
                              + chunks[-1].message_index_length + 40),
           "in the footer": size - 20,
           "after the header": 30}[where]
    # the oracle, from the intact file's chunk index: the chunks that end before the cut
    # (their message indexes are not needed: they are rebuilt)
    whole = sum(1 for ch in chunks if ch.chunk_start_offset + ch.chunk_length <= cut)
    folder = _cut_copy(w, tmp_path / "cut", cut)
    assert R.needs_recovery(folder)
    report = R.recover(folder)
    assert report.needed and report.messages == 10 * whole, report
    assert whole == {"in a chunk": 2, "in a message index": 3, "after the header": 0}.get(
        where, 5)
    for read in (anyreader_messages, mcap_messages):
        assert [m.seq for _, _, m in read(folder)] == list(range(10 * whole)), read.__name__
    assert (folder / "cut.mcap.cut").read_bytes() == w.mcap_path.read_bytes()[:cut]
    assert not R.needs_recovery(folder)
    assert not R.recover(folder).needed         # idempotent


def test_recover_leaves_out_payloads_that_do_not_decode_and_says_how_many(tmp_path) -> None:
    bad = [(3, KEYS.sample.key, os.urandom(200)), (12, KEYS.sample.key, b"\x00\x01\x00\x00")]
    w = _recording(tmp_path / "old", check=False, extra=bad)   # as an older recorder wrote
    folder = _cut_copy(w, tmp_path / "cut", w.mcap_path.stat().st_size - 30)
    report = R.recover(folder)
    assert report.undecodable == {"/" + KEYS.sample.key: 2}
    assert "2 payloads that do not decode" in report.summary()
    for read in (anyreader_messages, mcap_messages):
        assert [m.seq for _, _, m in read(folder)] == list(range(50)), read.__name__


def test_recover_after_an_interrupted_run_and_into_another_compression(tmp_path) -> None:
    from mcap.reader import make_reader

    w = _recording(tmp_path / "bag")
    folder = _cut_copy(w, tmp_path / "cut", w.mcap_path.stat().st_size - 30)
    (folder / ".recover" / "cut").mkdir(parents=True)         # what a killed recovery left
    (folder / ".recover" / "cut" / "cut.mcap").write_bytes(b"partial")
    report = R.recover(folder, "lz4")
    assert report.compression == "lz4" and not (folder / ".recover").exists()
    with open(folder / "cut.mcap", "rb") as f:
        assert {c.compression for c in make_reader(f).get_summary().chunk_indexes} == {"lz4"}
    assert len(anyreader_messages(folder)) == 50


def test_recover_keeps_the_file_name_of_a_renamed_folder(tmp_path) -> None:
    w = _recording(tmp_path / "bag")
    folder = tmp_path / "renamed"
    folder.mkdir()
    (folder / "bag.mcap").write_bytes(w.mcap_path.read_bytes()[:-30])
    R.recover(folder)
    assert sorted(p.name for p in folder.iterdir()) == ["bag.mcap", "bag.mcap.cut",
                                                         "metadata.yaml"]
    assert len(anyreader_messages(folder)) == 50 == len(mcap_messages(folder))


def test_recover_refuses_what_is_not_a_recording_folder(tmp_path) -> None:
    from bridge.errors import RecordingError

    w = _recording(tmp_path / "bag")
    with pytest.raises(RecordingError, match="rosbag2 folder") as err:
        R.recover(w.mcap_path)
    assert err.value.field == "path"
    (tmp_path / "bag" / "second.mcap").write_bytes(w.mcap_path.read_bytes())
    (tmp_path / "bag" / "metadata.yaml").unlink()     # else it names the one file
    with pytest.raises(RecordingError, match="2 .mcap files"):
        R.recover(tmp_path / "bag")
    with pytest.raises(RecordingError, match="expected one of none, zstd, lz4"):
        R.recover(tmp_path / "bag", "gzip")
    done = subprocess.run([sys.executable, "-m", "lfh_casadi.cli.record", "out", "--recover",
                           str(tmp_path / "bag")], cwd=REPO_ROOT, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 2 and "takes no output folder" in done.stderr


def test_recover_refuses_a_recording_whose_writer_still_runs(tmp_path) -> None:
    from bridge.errors import RecordingError

    w = R.RecordingWriter(tmp_path / "bag").open()
    w.write(KEYS.sample.key, M.Sample.ros_type, 1, M.encode(sample(0)))
    w.flush()
    size = w.mcap_path.stat().st_size
    with pytest.raises(RecordingError, match="is being written"):
        R.recover(tmp_path / "bag")
    assert w.mcap_path.stat().st_size == size and not (tmp_path / "bag" / "bag.mcap.cut").exists()
    w.close()                                   # the lock goes with the writer
    assert not R.recover(tmp_path / "bag").needed


@pytest.mark.timeout(60)
def test_the_recorder_writes_the_hosts_clock_offsets_that_both_readers_decode(tmp_path) -> None:
    """Two hosts answer clock queries, one 5 s ahead: the recording holds both offsets.

    The hosts here are queryables on ``lfh/<robot>/clock/<host>`` as ``lfh up
    --host`` serves them (``clock_reply``); the offsets are read back with
    rosbags and mcap, and checked against the 5 s put into the far host's
    clock, within half the round trip each measurement reports.
    """
    pytest.importorskip("zenoh")
    from bridge.config import BusSettings, open_session
    from bridge.nodes.recorder import Recorder, RecorderSettings
    from lfh_casadi.cli.up import clock_reply

    ahead = {"near": 0, "far": 5_000_000_000}
    ep = loopback_endpoint()
    with open_session(BusSettings(listen=[ep])) as s:
        queryables = [s.declare_queryable(
            KEYS.clock(host),
            lambda q, host=host: q.reply(KEYS.clock(host),
                                         clock_reply(host, time.time_ns() + ahead[host])))
            for host in ahead]
        settings = RecorderSettings(clock_period_s=0.3)
        with Recorder(KEYS, tmp_path / "bag", settings, bus=BusSettings(connect=[ep])) as rec:
            assert wait_until(lambda: rec.clock_records >= 3, 20.0)
            # offsets put on the bus by anyone else are not written
            s.put(KEYS.clock_offsets.key, M.encode(M.ClockOffsets({"near": (7, 1)})))
            assert wait_until(lambda: rec.status().counters.get(
                f"dropped/{KEYS.clock_offsets.key}/not_local", 0) == 1, 10.0)
        for q in queryables:
            q.undeclare()
    topic = "/" + KEYS.clock_offsets.key.replace("lfh/", "lfh/", 1)
    for read in (anyreader_messages, mcap_messages):
        got = [m for t, _, m in read(tmp_path / "bag") if t.endswith("/clock_offsets")]
        assert len(got) >= 3, (read.__name__, topic)
        for m in got:
            assert sorted(m.hosts) == ["far", "near"]
            for host, off, rtt in zip(m.hosts, m.offset_ns, m.rtt_ns, strict=True):
                assert 0 < rtt < 1_000_000_000
                assert abs(int(off) - ahead[host]) <= rtt // 2 + 1_000_000, (host, off, rtt)
