"""``lfh annotate --replay``: the edited force on the bus, heard by a real Zenoh subscriber.

Everything stays on 127.0.0.1: the subscriber listens on a free loopback
port, the replay connects to it, multicast scouting is off.
"""

from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

pytest.importorskip("zenoh")
pytest.importorskip("rosbags")

from matplotlib.backend_bases import KeyEvent  # noqa: E402

from bridge import decoding as D  # noqa: E402
from bridge import messages as M  # noqa: E402
from bridge.config import BusSettings, open_session  # noqa: E402
from bridge.keys import Keys  # noqa: E402
from bridge.replay import ForceReplay  # noqa: E402
from lfh_casadi.cli.annotate import open_replay  # noqa: E402
from lfh_casadi.editor.model import AnnotationModel  # noqa: E402
from lfh_casadi.editor.sink import ForceSink  # noqa: E402
from lfh_casadi.editor.view import AnnotateView  # noqa: E402
from lfh_casadi.errors import ValidationError  # noqa: E402
from lfh_casadi.session.model import Annotations  # noqa: E402
from tests.support.net import free_tcp_port as free_port  # noqa: E402

KEYS = Keys("replay_test")
DT = 0.005   # 200 Hz


class Listener:
    """A Zenoh peer listening on loopback that keeps every force it hears, with its arrival time."""

    def __init__(self) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.forces: list[tuple[float, M.Force]] = []
        self.replays: list[M.Replay] = []
        self.lock = threading.Lock()
        self.decoder = D.Decoder(KEYS)

    def __enter__(self) -> Listener:
        self._ctx = open_session(BusSettings(listen=[self.endpoint]))
        self.session = self._ctx.__enter__()
        self.sub = self.session.declare_subscriber(KEYS.force.key, self._on)
        self.sub_replay = self.session.declare_subscriber(KEYS.replay.key, self._on_replay)
        return self

    def __exit__(self, *exc) -> None:
        self.sub.undeclare()
        self.sub_replay.undeclare()
        self._ctx.__exit__(*exc)

    def _on(self, sample) -> None:
        msg = self.decoder.decode(sample.key_expr, sample.payload)
        if msg is not None:
            with self.lock:
                self.forces.append((time.perf_counter(), msg))

    def _on_replay(self, sample) -> None:
        msg = self.decoder.decode(sample.key_expr, sample.payload)
        if msg is not None:
            with self.lock:
                self.replays.append(msg)

    def got(self) -> list[tuple[float, M.Force]]:
        """Return the forces heard so far."""
        with self.lock:
            return list(self.forces)

    def wait_zero(self, timeout_s: float) -> bool:
        """Wait until a zero force (the end of a replay) arrives."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(not f.force_n.any() for _, f in self.got()):
                return True
            time.sleep(0.02)
        return False


def linked(replay: ForceReplay, listener: Listener, timeout_s: float = 10.0) -> bool:
    """Wait until the replay's session is linked to the listener's."""
    zid = str(listener.session.info.zid())
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if zid in {str(z) for z in replay.session.info.peers_zid()}:
            time.sleep(0.2)   # the subscriber's interest reaches the replay's publisher
            return True
        time.sleep(0.02)
    return False


def flight(n: int, d: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Times (200 Hz, from 3 s) and a force that is never zero."""
    t = 3.0 + np.arange(n) * DT
    f = np.column_stack([np.sin(3 * t) + 2.0, np.cos(2 * t), 0.5 * t][:d])
    return t, f


def key(v: AnnotateView, k: str) -> None:
    """Send key ``k`` to the window."""
    v.canvas.callbacks.process("key_press_event", KeyEvent("key_press_event", v.canvas, k))


@pytest.mark.timeout(60)
def test_b_replays_the_edited_force_from_the_cursor_at_the_recorded_timing():
    t, f = flight(240)   # 1.2 s
    model = AnnotationModel(t, f, Annotations([3.3, 3.9], [2.0, 0.4], length_scale=0.2))
    model.set_index(40)   # from t = 3.2 s: 200 samples, 1.0 s
    with Listener() as lis, ForceReplay(KEYS, BusSettings(connect=[lis.endpoint])) as replay:
        assert linked(replay, lis)
        assert isinstance(replay, ForceSink) and replay.target == KEYS.force.key
        view = AnnotateView(model, sink=replay)
        try:
            t_start = time.perf_counter()
            key(view, "b")
            assert replay.running and view.playing
            assert lis.wait_zero(10.0)
        finally:
            plt.close(view.fig)
    got = lis.got()
    forces = np.array([m.force_n for _, m in got[:-1]])
    stamps = np.array([m.stamp_ns for _, m in got[:-1]])
    expected = model.rho_hat()[40:, None] * f[40:]
    # every sample in order, equal to the edited force (float64 on the wire: exact)
    np.testing.assert_array_equal(stamps, np.round(t[40:] * 1e9).astype(np.int64))
    np.testing.assert_array_equal(forces, expected)
    assert not np.allclose(expected, f[40:])   # the edits changed the force
    assert {m.frame_id for _, m in got} == {"world"}
    # the last message is a zero force, after the last sample
    assert not got[-1][1].force_n.any() and got[-1][1].stamp_ns == stamps[-1]
    # paced at the recorded spacing: sample j heard about t[j] - t[40] after the start
    arrive = np.array([a for a, _ in got[:-1]]) - t_start
    lag = arrive - (t[40:] - t[40])
    assert lag.min() > -0.02 and np.median(lag) < 0.25, (lag.min(), np.median(lag))
    assert arrive[-1] - arrive[0] > 0.9 * (t[-1] - t[40])
    # beside each force, on the replay key: the editor's scale and the recorded force
    deadline = time.monotonic() + 5.0
    while len(lis.replays) < len(stamps) and time.monotonic() < deadline:
        time.sleep(0.02)
    reps = list(lis.replays)
    assert replay.published_replay == len(stamps) == len(reps)
    np.testing.assert_array_equal([r.stamp_ns for r in reps], stamps)
    np.testing.assert_array_equal([r.t for r in reps], t[40:])
    np.testing.assert_array_equal([r.rho_hat for r in reps], model.rho_hat()[40:])
    np.testing.assert_array_equal([r.force0_n for r in reps], f[40:])
    np.testing.assert_array_equal([r.force_n for r in reps], forces)
    # the scale the editor fitted through its edits: rho_hat near 2 at 3.3 s, near 0.4 at 3.9 s
    rho = np.array([r.rho_hat for r in reps])
    assert abs(rho[np.argmin(abs(t[40:] - 3.3))] - 2.0) < 0.3
    assert abs(rho[np.argmin(abs(t[40:] - 3.9))] - 0.4) < 0.3


@pytest.mark.timeout(60)
def test_b_again_stops_the_replay_and_the_device_gets_a_zero_force():
    t, f = flight(2000, d=2)   # 10 s of a 2-D session
    model = AnnotationModel(t, f)
    with Listener() as lis, ForceReplay(KEYS, BusSettings(connect=[lis.endpoint])) as replay:
        assert linked(replay, lis)
        view = AnnotateView(model, sink=replay)
        try:
            key(view, "b")
            time.sleep(0.4)
            key(view, "b")
            assert not replay.running and not view.playing
            assert lis.wait_zero(5.0)
            time.sleep(0.2)
        finally:
            plt.close(view.fig)
    got = lis.got()
    assert 20 < len(got) < 1000   # stopped early
    assert not got[-1][1].force_n.any()
    heard = np.array([m.force_n for _, m in got[:-1]])
    np.testing.assert_array_equal(heard[:, :2], f[: len(heard)])   # a 2-D force: z = 0
    assert not heard[:, 2].any()


def test_without_replay_b_says_so_and_publishes_nothing():
    t, f = flight(50)
    view = AnnotateView(AnnotationModel(t, f))
    try:
        key(view, "b")
        assert "--replay" in view.status and not view.playing
    finally:
        plt.close(view.fig)


def test_replay_needs_a_robot_for_a_session_file_and_an_open_session():
    ns = argparse.Namespace(robot=None, session=Path("flight.lfhs"),
                            replay=["tcp/127.0.0.1:9"], frame_id="world", speed=1.0)
    with pytest.raises(ValidationError) as err:
        open_replay(ns, frames=None)
    assert err.value.field == "robot" and "--robot" in str(err.value)
    with pytest.raises(ValidationError, match="not open"):
        ForceReplay(KEYS).start(np.arange(3.0), np.zeros((3, 3)))
    with pytest.raises(ValidationError):
        ForceReplay(KEYS, speed=0.0)
    ns.robot = "r9"
    with open_replay(ns, frames=None) as replay:
        assert replay.key == "lfh/r9/force" and replay.session is not None
    assert replay.session is None
