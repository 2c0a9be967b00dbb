"""The haptic-loop node over real Zenoh on 127.0.0.1: forces, watchdogs, bad payloads, gains."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from bridge import messages as M  # noqa: E402
from bridge.config import BusSettings, open_session  # noqa: E402
from bridge.keys import Keys  # noqa: E402
from bridge.nodes.haptic import HapticLoop, HapticSettings  # noqa: E402
from lfh_casadi.constraints.rows import ConstraintSet  # noqa: E402
from lfh_casadi.qp import binding  # noqa: E402
from lfh_casadi.qp.status import Status  # noqa: E402
from lfh_casadi.session.files import save_gains  # noqa: E402
from tests.support.net import free_tcp_port as free_port  # noqa: E402

pytestmark = pytest.mark.timeout(60)

KEYS = Keys("hl_test")
GAINS = M.Gains(("person", "tree"), [1.0, 0.5], [2.0, 1.5], "nominal")
# gains updates at once: the hot-reload tests check the new gains' force; the ramp
# (default 0.2 s) has its own tests below and in tests/lfh_casadi/loop/test_gain_ramp.py
# rows held as received (propagate=False): the peer's state below moves at X_V but keeps X_P,
# so propagated rows would drift between state messages; the closed forms hold the rows
SETTINGS = HapticSettings(dim=3, m_max=4, k_f=2.0, f_max=5.0, dt_ref=0.5, stale_s=0.1,
                          ramp_s=0.1, device_timeout_s=0.05, gains_ramp_s=0.0, propagate=False)
X_P, X_V, X_VD = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]), np.array([1.5, 0.3, 0.0])


def wall(h: float = 0.2, group: int = 0, k: int = 1) -> ConstraintSet:
    """``k`` walls ahead in +x (the closest at clearance ``h``)."""
    g = np.tile([[-1.0, 0.0, 0.0]], (k, 1))
    return ConstraintSet(h + 0.3 * np.arange(k), g, np.zeros((k, 3, 3)),
                         np.full(k, group, dtype=np.int64))


class Rig:
    """A haptic loop and a test peer feeding it (cmd_vel 1 kHz, state 100 Hz, rows 30 Hz)."""

    def __init__(self, settings: HapticSettings = SETTINGS) -> None:
        port = free_port()
        self.ep = f"tcp/127.0.0.1:{port}"
        self.loop = HapticLoop(KEYS, GAINS, settings, BusSettings(listen=[self.ep]),
                               status_period_s=0.2)
        self.rows = wall()
        self.send = {"cmd": True, "state": True, "cons": True}
        self.forces: list[tuple[float, M.Force]] = []
        self.samples: list[M.Sample] = []
        self.stops: list[M.VelocityCommand] = []
        self.status: list[M.Status] = []
        self.lock = threading.Lock()
        self._stop = threading.Event()

    def __enter__(self) -> Rig:
        self.loop.start()
        self._cm = open_session(BusSettings(connect=[self.ep]))
        s = self.session = self._cm.__enter__()
        self.subs = [
            s.declare_subscriber(KEYS.force.key, self._on(lambda b: self.forces.append(
                (time.monotonic(), M.decode_force(b))))),
            s.declare_subscriber(KEYS.sample.key, self._on(
                lambda b: self.samples.append(M.decode_sample(b)))),
            s.declare_subscriber(KEYS.cmd_vel.key, self._on(
                lambda b: self.stops.append(M.decode_cmd_vel(b)))),
            s.declare_subscriber(KEYS.status("haptic").key, self._on(
                lambda b: self.status.append(M.decode_status(b)))),
        ]
        self.pubs = {k: s.declare_publisher(getattr(KEYS, k).key)
                     for k in ("cmd_vel", "state", "constraints", "gains")}
        self.thread = threading.Thread(target=self._feed, daemon=True)
        self.thread.start()
        time.sleep(0.5)
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self.thread.join(2)
        for sub in self.subs:
            sub.undeclare()
        self._cm.__exit__(None, None, None)
        self.loop.stop()

    def _on(self, fn):
        def cb(sample):
            with self.lock:
                fn(sample.payload.to_bytes())
        return cb

    def _feed(self) -> None:
        j = 0
        t_next = time.monotonic()
        while not self._stop.is_set():
            if self.send["cmd"]:
                self.pubs["cmd_vel"].put(M.encode(M.VelocityCommand(X_VD, stamp_ns=time.time_ns())))
            if j % 10 == 0 and self.send["state"]:
                self.pubs["state"].put(M.encode(M.State(X_P, X_V, stamp_ns=time.time_ns())))
            if j % 33 == 0 and self.send["cons"]:
                self.pubs["constraints"].put(M.encode(M.ConstraintArray(self.rows, time.time_ns())))
            j += 1
            t_next += 1e-3
            time.sleep(max(0.0, t_next - time.monotonic()))

    def put(self, key: str, data: bytes) -> None:
        self.session.put(key, data)

    def clear(self) -> None:
        with self.lock:
            self.forces.clear()
            self.samples.clear()
            self.stops.clear()
            self.status.clear()

    def wait_status(self, pred, timeout_s: float = 3.0) -> M.Status:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            with self.lock:
                hits = [s for s in self.status if pred(s)]
            if hits:
                return hits[-1]
            time.sleep(0.05)
        with self.lock:
            last = self.status[-1] if self.status else None
        raise AssertionError(f"no matching status within {timeout_s} s; last: {last}")


def expected_force(rows: ConstraintSet, k1=GAINS.k1, k2=GAINS.k2) -> np.ndarray:
    s = SETTINGS
    solver = binding.load(3, s.m_max)
    u_ref = (X_VD - X_V) / s.dt_ref
    g = rows.group
    return solver.solve(X_V, u_ref, rows.h, rows.grad, rows.hess, k1=np.asarray(k1)[g],
                        k2=np.asarray(k2)[g], k_f=s.k_f, f_max=s.f_max).F


def test_each_command_gets_the_generated_solvers_force_and_a_resolvable_sample() -> None:
    with Rig() as rig:
        time.sleep(0.5)
        rig.clear()
        time.sleep(0.5)
        with rig.lock:
            forces, samples = list(rig.forces), list(rig.samples)
    want = expected_force(wall())
    assert np.linalg.norm(want) > 0.1                       # the wall is active
    assert len(forces) > 300 and len(samples) > 300
    for _, f in forces[-50:]:
        np.testing.assert_allclose(f.force_n, want, atol=1e-9)
    s = samples[-1]
    assert s.status & Status.WATCHDOG == 0
    np.testing.assert_allclose(s.x_v, X_V)
    np.testing.assert_allclose(s.u_ref, (X_VD - X_V) / SETTINGS.dt_ref)
    np.testing.assert_allclose(s.force_n, want, atol=1e-9)
    # the sample alone re-solves to its force (every QP input is in it)
    rows = s.constraints.constraints
    again = binding.load(3, SETTINGS.m_max).solve(
        s.x_v, s.u_ref, rows.h, rows.grad, rows.hess, k1=s.gains.k1[rows.group],
        k2=s.gains.k2[rows.group], k_f=s.k_f, f_max=SETTINGS.f_max).F
    np.testing.assert_allclose(again, s.force_n, atol=1e-12)
    stamps = {f.stamp_ns for _, f in forces}
    assert {x.stamp_ns for x in samples} & stamps            # force and sample share the stamp


def test_stale_state_ramps_the_force_to_zero_and_back() -> None:
    with Rig() as rig:
        time.sleep(0.3)
        rig.send["state"] = False
        # (on a loaded machine the rows may go stale for a moment too: wait for the state's trip)
        st = rig.wait_status(lambda s: s.watchdog == M.WATCHDOG_TRIPPED
                             and "stale state" in s.message)
        assert st.counters.get("watchdog/state_stale", 0) >= 1
        rig.clear()
        time.sleep(0.2)
        with rig.lock:
            zero = [f.force_n for _, f in rig.forces]
            flagged = all(s.status & Status.WATCHDOG for s in rig.samples)
        assert zero and np.allclose(zero, 0.0) and flagged
        rig.send["state"] = True
        rig.wait_status(lambda s: s.watchdog == M.WATCHDOG_OK)
        time.sleep(0.2)
        with rig.lock:
            mags = [np.linalg.norm(f.force_n) for _, f in rig.forces]
    # the force came back through a ramp, not a jump
    assert mags[-1] == pytest.approx(np.linalg.norm(expected_force(wall())), rel=1e-9)
    assert any(0 < m < mags[-1] * 0.9 for m in mags)


def test_stale_constraints_trip_the_watchdog_too() -> None:
    with Rig() as rig:
        rig.send["cons"] = False
        st = rig.wait_status(lambda s: s.watchdog == M.WATCHDOG_TRIPPED)
        assert "constraints" in st.message
        assert st.counters.get("watchdog/constraints_stale", 0) >= 1


def test_a_silent_device_gets_zero_force_and_the_drone_a_stop_command() -> None:
    with Rig() as rig:
        time.sleep(0.3)
        rig.send["cmd"] = False
        time.sleep(0.05)
        rig.clear()
        st = rig.wait_status(lambda s: s.watchdog == M.WATCHDOG_TRIPPED)
        time.sleep(0.3)
        with rig.lock:
            stops, forces = list(rig.stops), [f for _, f in rig.forces]
        assert "no device input" in st.message
        assert st.counters["watchdog/device_lost"] >= 1
        assert stops and all(np.allclose(c.vel_m_s, 0.0) for c in stops)
        assert forces and np.allclose(forces[-1].force_n, 0.0)
        # the loop does not take its own stop command for device input
        assert rig.loop.status().counters.get("watchdog/device_recovered", 0) == 0
        rig.clear()  # an OK status from before the trip must not count as the recovery
        rig.send["cmd"] = True
        st = rig.wait_status(lambda s: s.watchdog == M.WATCHDOG_OK)
        assert st.counters["watchdog/device_recovered"] >= 1


def test_malformed_payloads_at_1_khz_are_dropped_counted_and_the_loop_keeps_going() -> None:
    rng = np.random.default_rng(0)
    good = {"cmd_vel": M.encode(M.VelocityCommand(X_VD)), "state": M.encode(M.State(X_P, X_V)),
            "constraints": M.encode(M.ConstraintArray(wall())), "gains": M.encode(GAINS)}
    with Rig() as rig:
        time.sleep(0.3)
        rig.clear()
        time.sleep(1.0)  # the rate without the flood, on this machine, in this process
        with rig.lock:
            quiet = len(rig.forces)
        rig.clear()
        t_end = time.monotonic() + 1.0
        n = 0
        while time.monotonic() < t_end:
            name = ("cmd_vel", "state", "constraints", "gains")[n % 4]
            kind = n % 3
            if kind == 0:
                data = rng.bytes(int(rng.integers(0, 64)))
            elif kind == 1:
                data = good[name][: len(good[name]) // 2]
            else:
                data = bytearray(good[name])
                data[4:12] = rng.bytes(8)
                data = bytes(data)
            rig.put(getattr(KEYS, name).key, data)
            rig.put(KEYS.state.key, b"\x00" * (KEYS.state.max_bytes + 1))    # oversized
            n += 1
            time.sleep(1e-3)
        st = rig.wait_status(lambda s: sum(v for k, v in s.counters.items()
                                           if k.startswith("dropped/")) > n // 2)
        with rig.lock:
            forces = [f.force_n for _, f in rig.forces]
    drops = {k: v for k, v in st.counters.items() if k.startswith("dropped/")}
    assert any("cmd_vel/malformed" in k for k in drops), drops
    assert any("state/oversized" in k for k in drops), drops
    assert any("constraints/malformed" in k for k in drops), drops
    # the loop keeps answering: the flood is sent from this process, so it takes a share
    # of the same interpreter (measured 0.5-0.6 of the quiet rate here), never all of it
    assert quiet > 300 and len(forces) > 0.3 * quiet, (len(forces), quiet)
    arr = np.asarray(forces)
    assert np.isfinite(arr).all() and (np.linalg.norm(arr, axis=1) <= SETTINGS.f_max + 1e-9).all()
    assert rig.loop.counters.get("fault/step") == 0


def test_gains_hot_reload_from_a_message_and_from_a_gains_file(tmp_path: Path) -> None:
    path = tmp_path / "gains-grouped.toml"
    settings = HapticSettings(**{**SETTINGS.__dict__, "gains_file": str(path)})
    with Rig(settings) as rig:
        rig.put(KEYS.gains.key, M.encode(M.Gains(("person",), [4.0], [3.0], "fit:test")))
        time.sleep(0.3)
        with rig.lock:
            s = rig.samples[-1]
        assert s.gains.as_dict()["person"] == (4.0, 3.0) and s.gains.source == "fit:test"
        assert s.gains.as_dict()["tree"] == (0.5, 1.5)
        want = expected_force(wall(), k1=[4.0, 0.5], k2=[3.0, 1.5])
        np.testing.assert_allclose(s.force_n, want, atol=1e-9)
        save_gains(path, ["person", "tree"], np.array([[0.2, 0.3], [0.7, 0.8]]), variant="grouped")
        time.sleep(1.0)
        with rig.lock:
            s = rig.samples[-1]
        assert s.gains.as_dict() == {"person": (0.2, 0.3), "tree": (0.7, 0.8)}
        assert s.gains.source == "file:gains-grouped.toml"
        rig.put(KEYS.gains.key, M.encode(M.Gains(("dragon",), [1.0], [1.0])))
        st = rig.wait_status(lambda s: s.counters.get("gains/rejected", 0) >= 1)
        assert st.counters["gains/applied"] == 2


def test_rows_beyond_m_max_keep_the_closest_and_unknown_groups_get_default_gains() -> None:
    with Rig() as rig:
        rig.rows = ConstraintSet(np.array([3.0, 0.2, 2.0, 1.0, 0.5, 4.0]),
                                 np.tile([[-1.0, 0.0, 0.0]], (6, 1)), np.zeros((6, 3, 3)),
                                 np.array([0, 0, 1, 1, 5, 0]))
        time.sleep(0.5)
        with rig.lock:
            s = rig.samples[-1]
        rows = s.constraints.constraints
        np.testing.assert_allclose(np.sort(rows.h), [0.2, 0.5, 1.0, 2.0])
        assert s.gains.group_names[5] == "group_5"
        assert s.gains.as_dict()["group_5"] == SETTINGS.default_gains
        st = rig.wait_status(lambda s: "rows/truncated" in s.counters)
        assert st.counters["rows/unknown_group"] >= 1


def test_the_loops_fast_encoder_gives_the_bytes_of_bridge_messages() -> None:
    from bridge.nodes.haptic import _Encoder

    enc = _Encoder()
    rows = M.ConstraintArray(wall(k=3), 55, "world")
    for d in (2, 3):
        v = np.arange(1.0, 1.0 + d)
        cons = rows if d == 3 else M.ConstraintArray(ConstraintSet(
            [0.2], [[-1.0, 0.0]], np.zeros((1, 2, 2)), [1]), 9, "world")
        args = (123_456_789, 0.25, v, -v, 2 * v, 0.5 * v, cons, GAINS, 2.0, 0.5, 0.1 * v,
                64 | 16, 42, "world", 7.5)
        generic = M.typestore().serialize_cdr  # rosbags, not the fast path under test
        assert enc.sample(*args) == bytes(generic(M.Sample(*args)._to_ros(), M.Sample.ros_type))
        force = M.Force(0.1 * v, stamp_ns=5, frame_id="odom")
        assert enc.force(0.1 * v, 5, "odom") == bytes(generic(force._to_ros(), M.Force.ros_type))


# ---------------------------------------------------------------- ramped switches and blinded A/B

SET_A = {"person": (0.3, 0.6), "tree": (0.5, 1.5)}
SET_B = {"person": (3.0, 2.5), "tree": (1.2, 0.9)}


def test_a_gains_message_ramps_the_samples_gains_over_gains_ramp_s() -> None:
    # (stale_s 2 s: a state publisher starved on a loaded machine must not trip the stale
    # ramp, which scales the force, while the gains ramp is checked)
    settings = HapticSettings(**{**SETTINGS.__dict__, "gains_ramp_s": 0.1, "stale_s": 2.0})
    with Rig(settings) as rig:
        time.sleep(0.2)
        rig.put(KEYS.gains.key, M.encode(M.Gains(("person",), [4.0], [3.0], "fit:test")))
        time.sleep(0.4)
        with rig.lock:
            smp = sorted(rig.samples, key=lambda s: s.seq)
    ramp = [s for s in smp if s.gains.source == "fit:test (ramping)"]
    after = [s for s in smp if s.gains.source == "fit:test"]
    assert ramp and after and ramp[-1].seq < after[0].seq
    assert 0.08 <= after[0].t - ramp[0].t <= 0.15         # the ramp took gains_ramp_s
    k1 = [s.gains.k1[0] for s in ramp]
    assert np.all(np.diff(k1) >= -1e-12) and 1.0 <= k1[0] < k1[-1] < 4.0   # 1 -> 4, monotone
    assert all(s.gains.as_dict()["person"] == (4.0, 3.0) for s in after)    # ends exactly
    # each sample: the force of its rows and gains (every sample names the rows its QP took;
    # a sample of the stale ramp, which scales the force, is skipped)
    checked = 0
    for s in ramp:
        rows = s.constraints.constraints
        assert rows.m == 1, (s.seq, s.status)
        if s.status & Status.WATCHDOG:
            continue
        np.testing.assert_allclose(s.force_n, expected_force(rows, s.gains.k1, s.gains.k2),
                                   atol=1e-9, err_msg=f"status {s.status} seq {s.seq}")
        checked += 1
    assert checked > len(ramp) // 2, (checked, len(ramp))


class ScriptedStylus:
    """A stylus held still; ``press()`` holds button 1 for 50 ms. Renders nothing."""

    renders_force = False
    force_timeout_s = 0.05

    def __init__(self) -> None:
        self.buttons = 0

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass

    def read(self):
        from drivers.devices.haptic import StylusReading

        return StylusReading((0.0, 0.0, -40.0), self.buttons, time.monotonic())

    def command_force(self, f):
        return np.asarray(f, dtype=float)

    def stats(self) -> dict:
        return {}

    def press(self) -> None:
        self.buttons = 1
        time.sleep(0.05)
        self.buttons = 0


def test_blinded_a_b_switches_ramp_are_recorded_and_never_reach_the_device(tmp_path) -> None:
    from bridge.nodes.haptic import switch_request
    from bridge.nodes.recorder import Recorder
    from drivers.devices.node import DeviceNode, DeviceNodeSettings
    from lfh_casadi.cli.study import unblind

    files = {}
    for label, gains in (("a", SET_A), ("b", SET_B)):
        files[label] = tmp_path / f"gains-{label}.toml"
        save_gains(files[label], list(gains), np.array(list(gains.values())), variant="grouped")
    settings = HapticSettings(**{**SETTINGS.__dict__, "gains_ramp_s": 0.05,
                                 "gains_a_file": str(files["a"]),
                                 "gains_b_file": str(files["b"])})
    received: list[tuple[str, bytes]] = []   # every payload the device node's callbacks got
    subscribed: list[str] = []

    class SpyDevice(DeviceNode):
        def subscribe(self, key, callback, name, **kw):
            subscribed.append(key)

            def spy(sample):
                received.append((str(sample.key_expr), sample.payload.to_bytes()))
                callback(sample)
            return super().subscribe(key, spy, name, **kw)

    stylus = ScriptedStylus()
    rig = Rig(settings)
    rig.send["cmd"] = False                  # the device node drives the loop
    with rig:
        ep = [rig.ep]
        device = SpyDevice(KEYS, stylus, DeviceNodeSettings(ab_button=True),
                           BusSettings(connect=ep))
        with Recorder(KEYS, tmp_path / "bag", bus=BusSettings(connect=ep)):
            device.start()
            try:
                time.sleep(0.4)
                stylus.press()                                          # A -> B (button)
                time.sleep(0.3)
                rig.put(KEYS.gains.key, M.encode(switch_request("A")))  # B -> A (bus)
                time.sleep(0.3)
                rig.put(KEYS.gains.key, M.encode(switch_request("A")))  # already A
                rig.put(KEYS.gains.key, M.encode(M.Gains(("switch",), [1.0], [1.0],
                                                         "switch:C")))
                st = rig.wait_status(lambda s: s.counters.get("gains/switch_rejected", 0) >= 1
                                     and s.counters.get("gains/switch_same", 0) >= 1)
                stylus.press()                                          # A -> B (button)
                time.sleep(0.3)
                st = rig.wait_status(lambda s: s.counters.get("gains/switched", 0) >= 3)
            finally:
                device.stop()
            time.sleep(0.3)
        with rig.lock:
            smp = sorted(rig.samples, key=lambda s: s.seq)
            status = list(rig.status)
    assert st.counters["gains/switched"] == 3
    assert device.counters.get("ab/switch_requests") == 2
    # the labels are in the samples, with each set's own gains once its ramp is over
    labels = [s.gains.source for s in smp]
    assert {"ab:A", "ab:B", "ab:A (ramping)", "ab:B (ramping)"} <= set(labels)
    for s in smp:
        if s.gains.source in ("ab:A", "ab:B"):
            assert s.gains.as_dict() == (SET_A if s.gains.source == "ab:A" else SET_B)
    # ... and on nothing the device node receives: it subscribes to the force only
    assert subscribed == [KEYS.force.key] and len(received) > 500
    for _key, data in received:
        assert b"ab:" not in data and b"switch" not in data
        assert M.decode_force(data).frame_id == "world"
    assert all("ab:" not in s.message for s in status)
    assert any("gains blinded" in s.message for s in status)
    # the recording unblinds to the switches made: A, B, A, B
    rows = unblind(tmp_path / "bag")
    assert [r.label for r in rows] == ["A", "B", "A", "B"]
    for prev, r in zip(rows, rows[1:], strict=False):
        assert r.first_seq == prev.last_seq + 1               # contiguous, no sample lost
        assert r.ramp_end_s is not None and 0.04 <= r.ramp_end_s - r.start_s <= 0.1


def test_a_b_settings_are_checked_naming_the_field(tmp_path) -> None:
    from lfh_casadi.errors import ValidationError

    a, b = tmp_path / "gains-a.toml", tmp_path / "gains-b.toml"
    save_gains(a, ["person"], np.array([[0.3, 0.6]]), variant="grouped")
    save_gains(b, ["dragon"], np.array([[1.0, 1.0]]), variant="grouped")
    base = {**SETTINGS.__dict__}
    cases = [({"gains_a_file": str(a)}, "gains_b_file"),
             ({"gains_a_file": str(a), "gains_b_file": str(a), "gains_file": str(a)},
              "gains_file"),
             ({"gains_a_file": str(a), "gains_b_file": str(a), "ab_start": "C"}, "ab_start"),
             ({"gains_ramp_s": -0.1}, "gains_ramp_s")]
    for extra, field in cases:
        with pytest.raises(ValidationError, match=field):
            HapticSettings.from_mapping({**base, **extra})
    ok = HapticSettings(**{**base, "gains_a_file": str(a), "gains_b_file": str(b)})
    with pytest.raises(ValidationError, match=r"haptic\.gains_b_file.*dragon"):
        HapticLoop(KEYS, GAINS, ok)
    missing = HapticSettings(**{**base, "gains_a_file": str(a),
                                "gains_b_file": str(tmp_path / "nope.toml")})
    with pytest.raises(ValidationError, match=r"haptic\.gains_b_file"):
        HapticLoop(KEYS, GAINS, missing)
    with pytest.raises(ValidationError, match="target"):
        from bridge.nodes.haptic import switch_request

        switch_request("C")


@pytest.mark.parametrize("k", [1, 2, 3, 4])
def test_ramp_ticks_encode_samples_byte_for_byte_as_messages_encode(k) -> None:
    loop = HapticLoop(KEYS, GAINS, HapticSettings(**{**SETTINGS.__dict__, "gains_ramp_s": 1.0}))
    now = time.monotonic()
    # the inputs as the subscribers hand them to the servo (stamps on its clock, fresh)
    loop.servo.set_state(X_P, X_V, now + 0.002)
    rows = wall(k=k)
    rid = loop.servo.set_rows(rows, now + 0.002)
    loop.samples.remember(rid, M.ConstraintArray(rows, 7, "world"), rows)
    cmd = M.VelocityCommand(X_VD, stamp_ns=11)
    loop._step(cmd, now - 1e-3)       # a set taken by the very first tick applies at once
    loop.apply_gains({"person": (4.0, 3.0)}, "fit:long-source-name")
    seen = set()
    for i in range(4):
        _, smp = loop._step(cmd, now + i * 1e-3)
        data = smp(i)
        back = M.decode_sample(data)
        assert M.encode(back) == data and back.gains.source.endswith("(ramping)")
        seen.add(float(back.gains.k1[0]))
    assert len(seen) == 4                                  # a new gain on every tick
    loop.close()
