"""Recordings: rosbag2 + MCAP written by the recorder's writer, read back whole or truncated."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

pytest.importorskip("rosbags")

from bridge import messages as M  # noqa: E402
from bridge import recording as R  # noqa: E402
from bridge.errors import BusError, RecordingError  # noqa: E402
from bridge.keys import Keys  # noqa: E402
from lfh_casadi.constraints.rows import ConstraintSet  # noqa: E402
from lfh_casadi.errors import ValidationError  # noqa: E402
from lfh_casadi.qp.status import Status  # noqa: E402
from tests.support import REPO_ROOT

ROOT = REPO_ROOT
KEYS = Keys("r1")
GAINS = M.Gains(("person", "tree"), [1.0, 0.5], [2.0, 1.5], "nominal")


def rows(k: int, d: int = 3) -> ConstraintSet:
    """K rows in d dimensions, groups alternating 0/1."""
    g = np.zeros((k, d))
    g[:, 0] = -1.0
    return ConstraintSet(0.5 + np.arange(k), g, np.zeros((k, d, d)), np.arange(k) % 2)


def sample(j: int, status: int = 0, k: int = 2, t: float | None = None) -> M.Sample:
    """A haptic-loop sample with ``k`` rows at loop time ``t`` (default j ms)."""
    t = j * 1e-3 if t is None else t
    x = np.array([0.1 * j, 0.0, 1.0])
    return M.Sample(1_000_000 + j, t, x, [1.0, 0, 0], [1.5, 0, 0], [1.0, 0, 0],
                    M.ConstraintArray(rows(k)), GAINS, 1.0, 0.5, [0.0, 0.0, 0.0], status, j,
                    f_max=8.0)


def test_written_recording_reads_the_same_with_rosbags_and_with_our_reader(tmp_path) -> None:
    from rosbags.rosbag2 import Reader

    image = M.Image.from_array(np.arange(12, dtype=np.float32).reshape(3, 4), "32FC1")
    payloads = [(KEYS.sample.key, M.Sample.ros_type, M.encode(sample(j))) for j in range(50)]
    payloads += [(KEYS.image("depth").key, M.Image.ros_type, M.encode(image)),
                 (KEYS.force.key, M.Force.ros_type, M.encode(M.Force([1.0, 2.0, 3.0])))]
    with R.RecordingWriter(tmp_path / "bag", flush_s=0.05) as w:
        for i, (key, typ, data) in enumerate(payloads):
            w.write(key, typ, 10_000 + i, data)
            if i == 20:
                w.flush()  # several chunks
    assert (tmp_path / "bag" / "metadata.yaml").exists()
    report = R.ReadReport()
    ours = [(m.topic, m.ros_type, m.log_time_ns, m.data)
            for m in R.read_messages(tmp_path / "bag", report)]
    assert not report.truncated and report.messages == len(payloads)
    with Reader(tmp_path / "bag") as reader:
        theirs = sorted((c.topic, c.msgtype, t, bytes(raw)) for c, t, raw in reader.messages())
    assert sorted(ours) == theirs
    assert [m[3] for m in ours] == [p[2] for p in payloads]   # raw bytes, file order
    got = M.decode_image(ours[-2][3])
    np.testing.assert_array_equal(got.to_array(), image.to_array())


def test_a_recording_is_never_overwritten(tmp_path) -> None:
    (tmp_path / "bag").mkdir()
    with pytest.raises(ValidationError) as err:
        R.RecordingWriter(tmp_path / "bag")
    assert err.value.field == "path"


def test_session_from_samples_leaves_out_bad_input_watchdog_and_repeated_times() -> None:
    items = [sample(j) for j in range(10)]
    items[3] = sample(3, status=Status.BAD_INPUT)
    items[5] = sample(5, status=Status.WATCHDOG)
    items[7] = sample(7, t=items[6].t)          # time does not increase
    s = R.session_from_samples(items)
    assert s.n == 7
    assert s.group_names == ("person", "tree")
    np.testing.assert_allclose(s.theta0, [[1.0, 2.0], [0.5, 1.5]])
    assert (s.k_f, s.dt_ref, s.f_max, s.m, s.d) == (1.0, 0.5, 8.0, 2, 3)
    np.testing.assert_array_equal(s.group[0], [0, 1])


def test_session_rows_are_padded_to_the_largest_row_count() -> None:
    s = R.session_from_samples([sample(0, k=1), sample(1, k=4), sample(2, k=0)])
    assert s.m == 4
    np.testing.assert_array_equal(s.group[0], [0, -1, -1, -1])
    np.testing.assert_array_equal(s.group[2], [-1, -1, -1, -1])


def test_a_recording_without_samples_is_refused(tmp_path) -> None:
    with R.RecordingWriter(tmp_path / "bag") as w:
        w.write(KEYS.force.key, M.Force.ros_type, 1, M.encode(M.Force([0.0, 0.0, 0.0])))
    with pytest.raises(ValidationError) as err:
        R.load_session(tmp_path / "bag")
    assert err.value.field == "sample"
    assert isinstance(err.value, RecordingError) and "lfh/<robot>/sample" in str(err.value)


WRITER = textwrap.dedent("""
    import time
    from bridge import messages as M
    from bridge import recording as R
    from tests.bridge.test_recording import sample
    w = R.RecordingWriter({path!r}, flush_s={flush}).open()
    j = 0
    t_next = time.monotonic()
    while True:   # 1 kHz of samples until killed; log time = wall clock
        w.write("lfh/r1/sample", M.Sample.ros_type, time.time_ns(), M.encode(sample(j)))
        w.flush_due()
        j += 1
        if j == 300:
            print("ready", flush=True)
        t_next += 1e-3
        time.sleep(max(0.0, t_next - time.monotonic()))
""")


@pytest.mark.timeout(60)
@pytest.mark.parametrize("flush_s", [0.1])
def test_a_killed_writer_loses_at_most_0_2_s_and_the_cut_file_still_loads(tmp_path,
                                                                           flush_s) -> None:
    path = tmp_path / "killed"
    code = WRITER.format(path=str(path), flush=flush_s)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, cwd=ROOT)
    try:
        assert proc.stdout.readline().strip() == b"ready"
        time.sleep(1.0)
        t_kill = time.time_ns()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not (path / "metadata.yaml").exists()        # killed: no summary, no metadata
    report = R.ReadReport()
    msgs = list(R.read_messages(path, report))
    assert report.truncated
    lost_s = (t_kill - msgs[-1].log_time_ns) * 1e-9
    assert len(msgs) >= 1000
    assert lost_s <= 0.2, f"lost {lost_s:.3f} s"
    session = R.load_session(path)
    assert session.n == len(msgs)
    # the session loader of lfh fit reads it too (folder form and the .mcap file)
    from lfh_casadi.cli.inputs import load_any

    assert load_any(path).n == session.n
    assert load_any(R.mcap_files(path)[0]).n == session.n


def test_a_file_cut_inside_a_record_reads_up_to_the_cut(tmp_path) -> None:
    with R.RecordingWriter(tmp_path / "bag", flush_s=1.0) as w:
        for j in range(30):
            w.write(KEYS.sample.key, M.Sample.ros_type, j, M.encode(sample(j)))
            if j % 10 == 9:
                w.flush()
    data = R.mcap_files(tmp_path / "bag")[0].read_bytes()
    whole = len(list(R.read_messages(tmp_path / "bag")))
    assert whole == 30
    for cut in (len(data) // 3, len(data) // 2, 2 * len(data) // 3, len(data) - 5):
        f = tmp_path / f"cut{cut}.mcap"
        f.write_bytes(data[:cut])
        report = R.ReadReport()
        n = len(list(R.read_messages(f, report)))
        assert n in (0, 10, 20, 30)          # whole chunks only
        assert report.truncated or n == 30   # a cut in the summary loses nothing


def test_not_an_mcap_file_is_refused(tmp_path) -> None:
    f = tmp_path / "x.mcap"
    f.write_bytes(b"not mcap at all")
    with pytest.raises(ValidationError) as err:
        list(R.read_messages(f))
    assert isinstance(err.value, RecordingError) and isinstance(err.value, BusError)
    assert err.value.field == "path" and err.value.source == str(f) and "MCAP" in str(err.value)
    with pytest.raises(RecordingError, match="no such recording"):
        list(R.read_messages(tmp_path / "missing"))


def test_a_corrupt_record_stops_the_file_there_with_a_warning_and_keeps_what_came_before(
        tmp_path, caplog) -> None:
    with R.RecordingWriter(tmp_path / "bag", flush_s=1.0) as w:
        for j in range(30):
            w.write(KEYS.sample.key, M.Sample.ros_type, j, M.encode(sample(j)))
            if j % 10 == 9:
                w.flush()   # three chunks of ten samples
    data = bytearray(R.mcap_files(tmp_path / "bag")[0].read_bytes())
    chunks, pos = [], 8
    while pos + 9 <= len(data):   # the top-level records: opcode, uint64 length, body
        op, length = data[pos], int.from_bytes(data[pos + 1:pos + 9], "little")
        if op == 0x06:
            chunks.append(pos + 9)
        pos += 9 + length
    assert len(chunks) == 3
    # the third chunk's compression string claims more bytes than the chunk holds
    data[chunks[2] + 28:chunks[2] + 32] = (2**31).to_bytes(4, "little")
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    report = R.ReadReport()
    with caplog.at_level("WARNING", logger="bridge.recording.reader"):
        seqs = [M.decode_sample(m.data).seq for m in R.read_messages(bad, report)]
    assert seqs == list(range(20))
    assert report.truncated   # the file was not read to its footer
    assert any("corrupt record" in r.getMessage() and "string" in r.getMessage()
               for r in caplog.records), caplog.records


@pytest.mark.timeout(60)
def test_the_recorder_counts_samples_lost_before_it_by_their_seq(tmp_path) -> None:
    pytest.importorskip("zenoh")
    from bridge.config import BusSettings, open_session
    from bridge.nodes.recorder import Recorder
    from tests.support.net import loopback_endpoint, wait_until

    ep = loopback_endpoint()
    with open_session(BusSettings(listen=[ep])) as s:
        with Recorder(KEYS, tmp_path / "bag", bus=BusSettings(connect=[ep])) as rec:
            force = M.encode(M.Force([0.0, 0.0, 0.0]))
            # linked and subscribed once a force arrives
            assert wait_until(lambda: rec.received > 0, 20.0, 0.05,
                              each=lambda: s.put(KEYS.force.key, force))
            sent = [*range(10, 20), *range(25, 30), *range(3, 6)]   # 5 lost; then a restart
            for j in sent:
                s.put(KEYS.sample.key, M.encode(sample(j)))
                if j == 12:   # bytes that are no Sample: dropped, counted, not a seq
                    s.put(KEYS.sample.key, M.encode(sample(99))[:-8])
            assert wait_until(lambda: rec.per_key.get(KEYS.sample.key, 0) == len(sent), 10.0)
            counters = rec.status().counters
    assert rec.samples_missing == 5
    assert counters["samples/missing"] == 5 and counters["samples/gaps"] == 1, counters
    assert counters[f"dropped/{KEYS.sample.key}/undecodable"] == 1, counters
    assert counters["received"] == counters["written"] + 1
    got = [M.decode_sample(m.data).seq for m in R.read_messages(tmp_path / "bag")
           if m.key == KEYS.sample.key]
    assert got == sent


def test_a_hosts_recorder_records_its_hosts_keys_and_drains_every_channel_on_stop(
        tmp_path) -> None:
    zenoh = pytest.importorskip("zenoh")
    from bridge.config import BusSettings, open_session
    from bridge.nodes.recorder import Recorder
    from bridge.security import host_recording
    from tests.support.net import loopback_endpoint, wait_until

    hosts = {"operator": ("stylus", "record"), "drone": ("mavlink", "sdf", "record")}
    keys = host_recording(KEYS.robot, hosts, "drone")
    ep = loopback_endpoint()
    state = M.encode(M.State(np.zeros(3), np.zeros(3)))
    theirs = {KEYS.sample.key: M.encode(sample(1)), KEYS.force.key: M.encode(M.Force([1, 0, 0])),
              KEYS.cmd_vel.key: M.encode(M.VelocityCommand(np.zeros(3)))}
    with open_session(BusSettings(listen=[ep])) as s:
        with Recorder(KEYS, tmp_path / "bag", bus=BusSettings(connect=[ep]),
                      subscribe=keys) as rec:
            assert len(rec._writer_threads) == len(keys)
            assert wait_until(lambda: rec.received > 0, 20.0, 0.05,
                              each=lambda: s.put(KEYS.state.key, state))
            for key, payload in theirs.items():   # only the operator's nodes publish these
                for _ in range(50):
                    s.put(key, payload)
            s.put(KEYS.gains.key, M.encode(GAINS))   # no node of the rig publishes gains
            s.put(KEYS.pose("wall").key, M.encode(M.Pose(np.zeros(3))))
            before = rec.received
            block = zenoh.CongestionControl.BLOCK    # none lost before the recorder
            with rec._write_lock:   # the writer threads wait: the burst queues in the channels
                for _ in range(3000):
                    s.put(KEYS.state.key, state, congestion_control=block)
                s.put(KEYS.status("sdf").key, M.encode(M.Status("sdf", {}, {}, 0, "ok")))
                time.sleep(0.5)
            # leaving the block stops the recorder at once: what is queued must be written
        received, written = rec.received, rec.written
    per_key: dict[str, int] = {}
    for m in R.read_messages(tmp_path / "bag"):
        per_key[m.key] = per_key.get(m.key, 0) + 1
    assert not set(per_key) & set(theirs), per_key
    assert received == written == sum(per_key.values()), (received, written, per_key)
    assert received >= before + 3000 + 1
    assert per_key[KEYS.gains.key] == 1 and per_key[KEYS.pose("wall").key] == 1
    assert per_key[KEYS.status("sdf").key] >= 1
