"""The scripted stylus with the servo loop in its process, and the remote fallback.

Over real Zenoh on 127.0.0.1 with the real C servo: a test peer plays the
simulator (a still drone, one wall ahead). The stylus's servo loop must
publish forces that equal the closed form of the one-row CBF-QP for the
command it published (``cmd_vel`` = ``x_vd``), and the force must feed back
into the operator's command (its compliance). With ``loop = "remote"`` the
stylus only publishes ``cmd_vel`` and ``lfh run haptic``'s loop answers it.
"""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from bridge import cdr  # noqa: E402
from bridge import messages as M  # noqa: E402
from bridge.config import BusSettings, open_session  # noqa: E402
from bridge.keys import Keys  # noqa: E402
from bridge.nodes.haptic import HapticLoop, HapticSettings  # noqa: E402
from bridge.nodes.stylus import StylusNode, StylusSettings  # noqa: E402
from drivers.devices.servo_device import TimedServo  # noqa: E402
from lfh_casadi.constraints.rows import ConstraintSet  # noqa: E402
from lfh_casadi.scripted.operator import StylusSettings as OperatorSettings  # noqa: E402
from tests.support.net import free_tcp_port, wait_until  # noqa: E402

pytestmark = pytest.mark.timeout(90)

KEYS = Keys("stylus_servo")
GAINS = M.Gains(("person",), [1.0], [2.0], "nominal")
HAPTIC = HapticSettings(dim=3, m_max=4, k_f=1.0, f_max=10.0, dt_ref=0.5, stale_s=0.3,
                        ramp_s=0.1, gains_ramp_s=0.0)
H = 0.1
WALL = ConstraintSet(np.array([H]), np.array([[-1.0, 0.0, 0.0]]), np.zeros((1, 3, 3)),
                     np.array([0]))
WAYPOINTS = np.array([[20.0, 0.0, 1.0], [20.0, 5.0, 1.0]])   # far ahead, behind the wall
OPERATOR = OperatorSettings(wobble_gain=0.0)


def closed_form_force(x_vd: np.ndarray) -> np.ndarray:
    """One row ``u_x <= k1 h`` for a still drone: ``F = k_f (u_cbf - u_ref)``."""
    u_ref = x_vd / HAPTIC.dt_ref
    u = u_ref.copy()
    u[0] = min(u[0], GAINS.k1[0] * H)
    return HAPTIC.k_f * (u - u_ref)


class World:
    """A test peer: state (a still drone) at 100 Hz, the wall at 30 Hz; records the bus."""

    def __init__(self, ep: str) -> None:
        self.ep = ep
        self.got: dict[str, list] = {"force": [], "cmd_vel": [], "sample": []}
        self.lock = threading.Lock()
        self._stop = threading.Event()

    def __enter__(self) -> World:
        self._cm = open_session(BusSettings(connect=[self.ep]))
        s = self._cm.__enter__()
        dec = {"force": M.decode_force, "cmd_vel": M.decode_cmd_vel, "sample": M.decode_sample}
        self.subs = [s.declare_subscriber(getattr(KEYS, k).key, self._on(k, fn))
                     for k, fn in dec.items()]
        self.pubs = {k: s.declare_publisher(getattr(KEYS, k).key)
                     for k in ("state", "constraints")}
        self.thread = threading.Thread(target=self._feed, daemon=True)
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self.thread.join(2)
        for sub in self.subs:
            sub.undeclare()
        self._cm.__exit__(None, None, None)

    def _on(self, key, fn):
        def cb(sample):
            msg = fn(sample.payload.to_bytes())
            with self.lock:
                self.got[key].append((time.monotonic(), msg))
        return cb

    def _feed(self) -> None:
        j = 0
        while not self._stop.wait(0.01):
            self.pubs["state"].put(M.encode(M.State(np.array([0.0, 0.0, 1.0]), np.zeros(3),
                                                    stamp_ns=time.time_ns())))
            if j % 3 == 0:
                self.pubs["constraints"].put(M.encode(M.ConstraintArray(WALL, time.time_ns())))
            j += 1


@pytest.mark.parametrize("runner", [None, TimedServo], ids=["python-ticks", "c-timer"])
def test_the_stylus_servo_loop_publishes_the_closed_form_force_of_its_command(runner) -> None:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    make = None if runner is None else (lambda sv, rate: runner(sv, rate, rt_priority=0))
    node = StylusNode(KEYS, WAYPOINTS, StylusSettings(rate_hz=500.0), BusSettings(listen=[ep]),
                      OPERATOR, haptic=HAPTIC, gains=GAINS, runner=make)
    with node, World(ep) as world:
        assert wait_until(lambda: len(world.got["sample"]) > 200
                          and world.got["sample"][-1][1].status == 0, 20.0)
        time.sleep(0.3)
        with world.lock:
            samples = [m for _, m in world.got["sample"][-100:]]
            cmds = {m.stamp_ns: m for _, m in world.got["cmd_vel"]}
            forces = {m.stamp_ns: m for _, m in world.got["force"]}
    fresh = [s for s in samples if s.status == 0]
    assert len(fresh) > 50
    for s in fresh:
        np.testing.assert_allclose(s.force_n, closed_form_force(s.x_vd), atol=1e-12)
        # the drone's command and the force of the same tick carry the sample's stamp
        if s.stamp_ns in cmds:
            np.testing.assert_allclose(cmds[s.stamp_ns].vel_m_s, s.x_vd, atol=1e-12)
        if s.stamp_ns in forces:
            np.testing.assert_allclose(forces[s.stamp_ns].force_n, s.force_n, atol=1e-12)
    assert len(set(cmds) & {s.stamp_ns for s in fresh}) > 20
    # the operator yields: x_vd = intent + compliance F, and the wall pushes back in -x
    f = np.array([s.force_n for s in fresh])
    assert np.all(f[:, 0] < -0.1)
    # intent along +x at the operator's speed (no wobble): x_vd_x = speed + compliance F_x
    x_vd = np.array([s.x_vd for s in fresh])
    speed = OPERATOR.speed
    np.testing.assert_allclose(x_vd[:, 0], speed + OPERATOR.compliance * f[:, 0], atol=0.05)
    assert node.loop.status().counters["servo/overflows"] == 0


def test_the_servo_loops_command_bytes_are_a_velocity_command() -> None:
    vel = (0.25, -1.5, 3.0)
    raw = cdr.pack_stamped_pair(1_797_000_000_123_456_789, "world", vel, (0.0, 0.0, 0.0))
    want = M.encode(M.VelocityCommand(np.array(vel), np.zeros(3), 1_797_000_000_123_456_789,
                                      "world"))
    assert raw == want


def test_the_remote_fallback_stylus_publishes_cmd_vel_that_the_haptic_loop_answers() -> None:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    loop = HapticLoop(KEYS, GAINS, dataclasses.replace(HAPTIC, device_timeout_s=0.2),
                      BusSettings(listen=[ep]))
    node = StylusNode(KEYS, WAYPOINTS, StylusSettings(rate_hz=500.0, loop="remote"),
                      BusSettings(connect=[ep]), OPERATOR)
    assert node.loop is None and node.servo is None
    with loop, World(ep) as world, node:
        assert wait_until(lambda: node.forces > 100 and len(world.got["sample"]) > 100, 20.0)
        time.sleep(0.2)
        with world.lock:
            samples = [m for _, m in world.got["sample"][-50:]]
    fresh = [s for s in samples if s.status == 0]
    assert fresh
    for s in fresh:    # the remote loop holds the rows as received: the same closed form
        np.testing.assert_allclose(s.force_n, closed_form_force(s.x_vd), atol=1e-9)


def test_a_blinded_a_b_switch_in_the_servo_loop_ramps_and_is_recorded_in_the_samples(
        tmp_path) -> None:
    """The servo loop in the device process holds sets A and B and switches on a bus request.

    Before the switch every fresh sample's force is set A's closed form, after
    the ramp set B's; during the ramp the force moves by small steps (no jump
    of the size A -> B); the label is in the samples' gains source only.
    """
    from bridge.nodes.haptic import switch_request
    from lfh_casadi.session.files import save_gains

    sets = {"A": (0.5, 2.0), "B": (3.0, 1.0)}          # k1 0.5 -> 3: F_x moves by 0.25 N
    files = {}
    for label, gains in sets.items():
        files[label] = tmp_path / f"gains-{label}.toml"
        save_gains(files[label], ["person"], np.array([gains]), variant="grouped")
    haptic = dataclasses.replace(HAPTIC, gains_ramp_s=0.2, gains_a_file=str(files["A"]),
                                 gains_b_file=str(files["B"]))
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    node = StylusNode(KEYS, WAYPOINTS, StylusSettings(rate_hz=500.0), BusSettings(listen=[ep]),
                      OPERATOR, haptic=haptic, gains=GAINS,
                      runner=lambda sv, rate: TimedServo(sv, rate, rt_priority=0))
    with node, World(ep) as world:
        assert wait_until(lambda: len(world.got["sample"]) > 200
                          and world.got["sample"][-1][1].status == 0, 20.0)
        with open_session(BusSettings(connect=[ep])) as s:
            pub = s.declare_publisher(KEYS.gains.key)
            time.sleep(0.2)
            pub.put(M.encode(switch_request("toggle")))
            assert wait_until(lambda: any(m.gains.source == "ab:B" for _, m in
                                          list(world.got["sample"])[-50:]), 10.0)
            time.sleep(0.3)
        with world.lock:
            samples = sorted((m for _, m in world.got["sample"]), key=lambda m: m.seq)

    def k1_force(x_vd: np.ndarray, k1: float) -> np.ndarray:
        u_ref = x_vd / HAPTIC.dt_ref
        u = u_ref.copy()
        u[0] = min(u[0], k1 * H)
        return HAPTIC.k_f * (u - u_ref)

    labels = [m.gains.source for m in samples]
    assert {"ab:A", "ab:B", "ab:B (ramping)"} <= set(labels)
    fresh = [m for m in samples if m.status == 0]
    for m in fresh:
        if m.gains.source in ("ab:A", "ab:B"):
            k1 = sets[m.gains.source[-1]][0]
            np.testing.assert_allclose(m.force_n, k1_force(m.x_vd, k1), atol=1e-9)
    # continuity: over the switch the force moves by small steps per tick, not one jump
    i0 = labels.index("ab:B (ramping)")
    i1 = labels.index("ab:B")
    window = [m for m in samples[i0 - 5:i1 + 5] if m.status == 0]
    jump = abs(k1_force(window[0].x_vd, 3.0)[0] - k1_force(window[0].x_vd, 0.5)[0])
    steps = np.abs(np.diff([m.force_n[0] for m in window]))
    assert jump > 0.2 and steps.max() < 0.2 * jump
    assert 0.1 <= (samples[i1].stamp_ns - samples[i0].stamp_ns) / 1e9 <= 0.4
