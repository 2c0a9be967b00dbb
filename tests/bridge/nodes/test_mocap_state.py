"""The mocap-state node over Zenoh on 127.0.0.1: poses published here, states checked.

A scripted trajectory (a circle at 1 m/s, analytic velocity) is "captured"
with 0.2 mm noise and published 3 ms after its capture stamp, as a mocap
node would. Checked: the state's velocity against the analytic one, the
latency compensation (the state holds for its own stamp, not the pose's),
the angular velocity of the body's yaw (nose along the circle: 1 rad/s),
outliers rejected, a dropout that goes stale (no state, TRIPPED status) and
a recovery without a jump.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from bridge import messages as M  # noqa: E402
from bridge.config import BusSettings, open_session  # noqa: E402
from bridge.keys import Keys  # noqa: E402
from bridge.nodes.mocap_state import (  # noqa: E402
    MocapStateNode,
    MocapStateSettings,
    settings_replace,
)
from lfh_casadi.errors import ValidationError  # noqa: E402
from tests.support.net import free_tcp_port, wait_until  # noqa: E402

pytestmark = pytest.mark.timeout(60)

RATE_HZ = 120.0
NOISE_M = 0.0002
DELAY_S = 0.003


def truth(t: float) -> tuple[np.ndarray, np.ndarray]:
    """Circle of radius 1 m at 1 m/s around (0, 0, 1)."""
    return (np.array([np.cos(t), np.sin(t), 1.0]), np.array([-np.sin(t), np.cos(t), 0.0]))


class Mocap:
    """Publishes the drone's poses at RATE_HZ on its own thread, with scripted faults."""

    def __init__(self, session, keys: Keys, t0_ns: int) -> None:
        self.pub = session.declare_publisher(keys.pose("drone").key)
        self.t0_ns = t0_ns
        self.rng = np.random.default_rng(3)
        self.paused = threading.Event()
        self.outlier_at: set[int] = set()
        #: set: poses are captured (stamped) but held back, sent in a burst when cleared
        self.held = threading.Event()
        self._backlog: list[bytes] = []
        self.bursts: list[int] = []
        self.stop = threading.Event()
        self.sent = 0
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self) -> None:
        k = 0
        next_t = time.monotonic()
        while not self.stop.is_set():
            next_t += 1.0 / RATE_HZ
            self.stop.wait(max(0.0, next_t - time.monotonic()))
            k += 1
            if self.paused.is_set():
                continue
            stamp = time.time_ns() - int(DELAY_S * 1e9)        # captured 3 ms ago
            t = (stamp - self.t0_ns) * 1e-9
            p, _ = truth(t)
            p = p + self.rng.normal(0.0, NOISE_M, 3)
            yaw = t + np.pi / 2                                  # the nose along the circle
            q = [0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)]
            if k in self.outlier_at:
                p = p + np.array([0.0, 0.0, 0.12])               # a reflection, 12 cm off
            payload = M.encode(M.Pose(p, q, stamp_ns=stamp))
            if self.held.is_set():
                self._backlog.append(payload)
                continue
            if self._backlog:
                self.bursts.append(len(self._backlog))
            for late in self._backlog:                           # delivered late, in order
                self.pub.put(late)
                self.sent += 1
            self._backlog.clear()
            self.pub.put(payload)
            self.sent += 1


def test_state_from_noisy_poses_tracks_the_truth_rejects_outliers_and_goes_stale() -> None:
    keys = Keys("ms")
    port = free_tcp_port()
    states: list[M.State] = []
    statuses: list[M.Status] = []
    node = MocapStateNode(keys, MocapStateSettings(), BusSettings(listen=port))
    with node, open_session(BusSettings(connect=(f"tcp/127.0.0.1:{port}",))) as s:
        s.declare_subscriber(keys.state.key,
                             lambda x: states.append(M.decode_state(x.payload.to_bytes())))
        s.declare_subscriber(keys.status("mocap-state").key,
                             lambda x: statuses.append(M.decode_status(x.payload.to_bytes())))
        t0 = time.time_ns()
        mocap = Mocap(s, keys, t0)
        mocap.outlier_at = {150, 151, 230}
        mocap.thread.start()
        try:
            assert wait_until(lambda: mocap.sent > 300, timeout_s=10.0)
            flight = list(states)
            assert len(flight) > 200
            t = np.array([(st.stamp_ns - t0) * 1e-9 for st in flight])
            keep = t > 0.5                                       # after the warm-up
            vel_err = [np.linalg.norm(st.vel_m_s - truth(tt)[1])
                       for st, tt, ok in zip(flight, t, keep, strict=True) if ok]
            rms = float(np.sqrt(np.mean(np.square(vel_err))))
            assert rms <= 0.05                                   # 5 % of 1 m/s
            # the body turns at 1 rad/s about z (yaw rate = speed / radius)
            w_err = [np.linalg.norm(st.ang_vel_rad_s - [0.0, 0.0, 1.0])
                     for st, ok in zip(flight, keep, strict=True) if ok]
            assert max(w_err) < 1e-3, max(w_err)
            # the state holds for its own stamp: the 3 ms (+ bus) delay is compensated
            pos_err = np.array([np.linalg.norm(st.pos_m - truth(tt)[0])
                                for st, tt, ok in zip(flight, t, keep, strict=True) if ok])
            assert np.median(pos_err) < 0.001                    # 3 ms at 1 m/s would be 3 mm
            assert pos_err.max() < 0.01                          # no outlier got through
            assert node.counters.get("pose/outlier") == 3
            assert node.status().watchdog == M.WATCHDOG_OK

            # dropout: the drone is lost for 0.3 s
            mocap.paused.set()
            assert wait_until(lambda: node.counters.get("tracking/lost") == 1, timeout_s=2.0), \
                node.counters.snapshot()
            time.sleep(0.05)
            n_lost = len(states)
            assert wait_until(lambda: any(st.watchdog == M.WATCHDOG_TRIPPED
                                          and "lost" in st.message for st in statuses), 2.0)
            time.sleep(0.25)
            assert len(states) == n_lost                         # stale: nothing published
            # recovery: where the drone is by now, flying on; no jump of the velocity
            mocap.paused.clear()
            assert wait_until(lambda: len(states) > n_lost + 30, timeout_s=3.0)
            after = states[n_lost:]
            first = after[0]
            tt = (first.stamp_ns - t0) * 1e-9
            assert np.linalg.norm(first.vel_m_s - truth(tt)[1]) < 0.15
            assert np.linalg.norm(first.pos_m - truth(tt)[0]) < 0.005
            assert node.counters.get("tracking/recovered") == 1
            assert all(np.linalg.norm(a.vel_m_s - b.vel_m_s) < 0.1
                       for a, b in zip(after, after[1:], strict=False))
        finally:
            mocap.stop.set()
            mocap.thread.join(2.0)


def test_rig_table_settings_name_an_unknown_or_bad_key() -> None:
    st = MocapStateSettings.from_mapping({"body": "cf1", "pos_noise_m": 0.0005})
    assert st.body == "cf1" and st.filter.pos_noise_m == 0.0005
    with pytest.raises(ValidationError, match="mocap-state.speed"):
        MocapStateSettings.from_mapping({"speed": 1})
    with pytest.raises(ValidationError, match="mocap-state.max_gap_s"):
        MocapStateSettings.from_mapping({"max_gap_s": -1})
    with pytest.raises(ValidationError, match="body"):
        MocapStateSettings(body="drone 1")


def test_poses_delivered_late_continue_the_track_without_a_new_warm_up() -> None:
    # a loaded machine: the poses are captured on time but reach the node 0.25 s late, in
    # a burst. The node reports the silence (no pose for max_gap_s), then takes the late
    # poses as what they are, the same track (their stamps have no gap): a state for each
    # of them, no new warm-up, no jump; only a gap in the stamps starts a new track
    keys = Keys("ms-late")
    port = free_tcp_port()
    states: list[M.State] = []
    # 0.1 s: a starved publisher thread in this test must not make a gap in the stamps
    settings = settings_replace(MocapStateSettings(), max_gap_s=0.1)
    node = MocapStateNode(keys, settings, BusSettings(listen=port))
    with node, open_session(BusSettings(connect=(f"tcp/127.0.0.1:{port}",))) as s:
        s.declare_subscriber(keys.state.key,
                             lambda x: states.append(M.decode_state(x.payload.to_bytes())))
        t0 = time.time_ns()
        mocap = Mocap(s, keys, t0)
        mocap.thread.start()
        try:
            assert wait_until(lambda: len(states) > 100, timeout_s=10.0)
            mocap.held.set()
            assert wait_until(lambda: node.counters.get("tracking/lost") == 1, timeout_s=2.0)
            assert node.status().watchdog == M.WATCHDOG_TRIPPED
            time.sleep(0.15)
            n_states, n_published, n_sent = len(states), node.published, mocap.sent
            mocap.held.clear()
            assert wait_until(lambda: mocap.sent > n_sent + 60, timeout_s=5.0)
            assert wait_until(lambda: node.counters.get("tracking/recovered") == 1, 2.0)
            time.sleep(0.1)                                       # the last ones delivered
            sent = mocap.sent - n_sent                            # the burst, then on time
            assert mocap.bursts and mocap.bursts[0] >= 20, mocap.bursts
            # every late pose gave a state (a new track would have taken 7 to warm up)
            assert node.published - n_published >= sent - 2, (node.published - n_published,
                                                               sent, mocap.bursts)
            assert node.counters.get("tracking/lost") == 1        # no restart
            after = states[n_states:]
            for a, b in zip(after, after[1:], strict=False):
                assert np.linalg.norm(a.vel_m_s - b.vel_m_s) < 0.1
            # the first late state holds the velocity the drone had when its pose was
            # captured (up to 0.25 s before the state's stamp: the prediction is clamped)
            st = after[0]
            t_st = (st.stamp_ns - t0) * 1e-9
            assert min(np.linalg.norm(st.vel_m_s - truth(t_st - lag)[1])
                       for lag in np.arange(0.0, 0.5, 0.005)) < 0.05
            assert node.status().watchdog == M.WATCHDOG_OK
        finally:
            mocap.stop.set()
            mocap.thread.join(2.0)
