"""The device node with the servo loop (``lfh run touch --loop servo``) over Zenoh on 127.0.0.1.

Real parts: the C servo in the stand-in HD library's scheduler thread
(``tests/support/peers/fake_hd.c``, which logs every force it was given),
the device node and its :class:`bridge.nodes.servo_loop.ServoLoop`, and a
test peer that plays the simulator (state at 100 Hz, one wall at 30 Hz).
The force the fake device rendered is held against the closed form of the
one-row CBF-QP mapped to the device frame with numpy; a gains message must
reach its new force through a ramp; a silent state publisher must ramp the
rendered force to zero; the samples must come at the servo's rate,
contiguous, and decode.
"""

from __future__ import annotations

import ctypes
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from bridge import messages as M  # noqa: E402
from bridge.config import BusSettings, open_session  # noqa: E402
from bridge.keys import Keys  # noqa: E402
from bridge.nodes.haptic import HapticSettings  # noqa: E402
from bridge.nodes.servo_loop import ServoLoop, servo_settings  # noqa: E402
from drivers.devices.node import DeviceNode, DeviceNodeSettings  # noqa: E402
from drivers.devices.servo_device import ServoHapticsDevice  # noqa: E402
from lfh_casadi.constraints.rows import ConstraintSet  # noqa: E402
from lfh_casadi.loop.servo import Servo  # noqa: E402
from lfh_casadi.loop.stylus import StylusMapping  # noqa: E402
from lfh_casadi.qp.status import Status  # noqa: E402
from tests.support.fake_hd import build_fake_hd  # noqa: E402
from tests.support.net import free_tcp_port, wait_until  # noqa: E402

CC = shutil.which("cc") or shutil.which("gcc")
pytestmark = [pytest.mark.skipif(CC is None, reason="no C compiler"), pytest.mark.timeout(90)]

KEYS = Keys("servo_node")
GAINS = M.Gains(("person", "tree"), [1.0, 0.5], [2.0, 1.5], "nominal")
# stale_s spans many periods of the 100 Hz state: a loaded 2-core machine delays the feeder
HAPTIC = HapticSettings(dim=3, m_max=4, k_f=1.5, f_max=5.0, dt_ref=0.5, stale_s=0.3,
                        ramp_s=0.1, gains_ramp_s=0.2)
MAPPING = StylusMapping()                      # world x = -device z, y = -device x, z = device y
STYLUS_MM = (0.0, 0.0, -60.0)                  # pushed away: forward
H = 0.2
WALL = ConstraintSet(np.array([H]), np.array([[-1.0, 0.0, 0.0]]), np.zeros((1, 3, 3)),
                     np.array([0]))
LOG_FIELDS = 12                                # FAKE_HD_LOG_FIELDS


def reference_device_force(k1: float) -> np.ndarray:
    """The one-row CBF-QP in closed form for a still drone, mapped to the device frame.

    x_v = 0, so the row reads ``g.u + k1 h >= 0`` with ``g = -e_x``: ``u_x <= k1 h``; the
    projection of ``u_ref`` clips ``u_x``; ``F = k_f (u_cbf - u_ref)``, ``|F| <= f_max``;
    ``F_dev = M^T F`` (force_scale 1).
    """
    p = np.asarray(STYLUS_MM) - np.asarray(MAPPING.neutral_mm)
    e = MAPPING.matrix @ p                       # world displacement [mm]
    n = np.linalg.norm(e)
    x_vd = MAPPING.scale_m_s_per_mm * e * max(0.0, n - MAPPING.dead_band_mm) / n
    u_ref = x_vd / HAPTIC.dt_ref
    u_cbf = u_ref.copy()
    u_cbf[0] = min(u_ref[0], k1 * H)
    f = HAPTIC.k_f * (u_cbf - u_ref)
    f *= min(1.0, HAPTIC.f_max / max(np.linalg.norm(f), 1e-300))
    return MAPPING.matrix.T @ f


class Peer:
    """The device node with the servo on the fake HD library, and a simulator-like peer."""

    def __init__(self, fake_hd: Path) -> None:
        self.fake = ctypes.CDLL(str(fake_hd))
        f = self.fake
        f.fake_hd_set_position.argtypes = [ctypes.c_double] * 3
        f.fake_hd_log_start.argtypes = [ctypes.c_long]
        f.fake_hd_log_read.argtypes = [ctypes.c_void_p, ctypes.c_long]
        f.fake_hd_log_read.restype = ctypes.c_long
        f.fake_hd_set_realtime.argtypes = [ctypes.c_int]
        f.fake_hd_set_realtime(80)
        assert f.fake_hd_log_start(1 << 17) == 0
        f.fake_hd_set_position(*STYLUS_MM)
        self.ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.servo = Servo(servo_settings(HAPTIC, ring_capacity=1 << 14), MAPPING)
        dev = ServoHapticsDevice(self.servo, fake_hd)
        loop = ServoLoop(KEYS, GAINS, HAPTIC, self.servo, runner_stats=dev.stats,
                         status_period_s=0.2)
        self.node = DeviceNode(KEYS, dev, DeviceNodeSettings(mapping=MAPPING),
                               BusSettings(listen=[self.ep]), loop=loop, runner=dev)
        self.send = {"state": True, "cons": True}
        self.samples: list[M.Sample] = []
        self.forces: list[M.Force] = []
        self.cmds: list[M.VelocityCommand] = []
        self.status: list[M.Status] = []
        self.lock = threading.Lock()
        self._stop = threading.Event()

    def __enter__(self) -> Peer:
        self.node.start()
        self._cm = open_session(BusSettings(connect=[self.ep]))
        s = self.session = self._cm.__enter__()
        decode = {KEYS.sample.key: (self.samples, M.decode_sample),
                  KEYS.force.key: (self.forces, M.decode_force),
                  KEYS.cmd_vel.key: (self.cmds, M.decode_cmd_vel),
                  KEYS.status("haptic").key: (self.status, M.decode_status)}
        self.subs = [s.declare_subscriber(k, self._on(out, fn)) for k, (out, fn) in decode.items()]
        self.pubs = {k: s.declare_publisher(getattr(KEYS, k).key)
                     for k in ("state", "constraints", "gains")}
        self.thread = threading.Thread(target=self._feed, daemon=True)
        self.thread.start()
        # fresh inputs reached the servo, its force is up and samples flow to this peer
        assert wait_until(lambda: self.samples and self.samples[-1].status == 0
                          and len(self.samples[-1].constraints.constraints.h) == 1, 20.0), (
            self.samples[-1:], self.status[-1:])
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self.thread.join(2)
        for sub in self.subs:
            sub.undeclare()
        self._cm.__exit__(None, None, None)
        self.node.stop()
        self.servo.close()

    def _on(self, out, decode):
        def cb(sample):
            msg = decode(sample.payload.to_bytes())
            with self.lock:
                out.append(msg)
        return cb

    def _feed(self) -> None:
        j = 0
        while not self._stop.wait(0.01):
            if self.send["state"]:
                self.pubs["state"].put(M.encode(M.State(np.array([0.0, 0.0, 1.0]), np.zeros(3),
                                                        stamp_ns=time.time_ns())))
            if j % 3 == 0 and self.send["cons"]:
                self.pubs["constraints"].put(M.encode(M.ConstraintArray(WALL, time.time_ns())))
            j += 1

    def log(self) -> np.ndarray:
        """The fake scheduler's ticks that set a force: (n, 12), force in columns 7:10."""
        out = np.zeros((1 << 17, LOG_FIELDS))
        n = self.fake.fake_hd_log_read(out.ctypes.data, out.shape[0])
        log = out[:n]
        return log[log[:, 10] == 1]


@pytest.fixture
def peer(tmp_path: Path):
    with Peer(build_fake_hd(tmp_path)) as p:
        yield p


def test_the_device_renders_the_closed_form_force_of_the_bus_inputs(peer: Peer) -> None:
    want = reference_device_force(GAINS.k1[0])
    assert np.linalg.norm(want) > 0.5                       # the wall pushes back
    time.sleep(0.3)
    np.testing.assert_allclose(peer.log()[-100:, 7:10], np.tile(want, (100, 1)), atol=1e-9)
    with peer.lock:
        s, cmd, force = peer.samples[-1], peer.cmds[-1], peer.forces[-1]
    # the sample alone re-solves to its force, in the closed form (its own numbers)
    u = s.u_ref.copy()
    rows = s.constraints.constraints
    k1 = s.gains.k1[rows.group[0]]
    u[0] = min(u[0], k1 * rows.h[0])                       # still drone: B = k1 h
    np.testing.assert_allclose(s.force_n, HAPTIC.k_f * (u - s.u_ref), atol=1e-12)
    np.testing.assert_allclose(MAPPING.matrix.T @ s.force_n, want, atol=1e-9)
    np.testing.assert_allclose(force.force_n, s.force_n, atol=1e-12)
    np.testing.assert_allclose(cmd.vel_m_s, s.x_vd, atol=1e-12)   # the drone gets x_vd
    assert s.f_max == HAPTIC.f_max and s.k_f == HAPTIC.k_f
    assert wait_until(lambda: peer.status and peer.status[-1].watchdog == M.WATCHDOG_OK, 3.0)
    st = peer.status[-1]
    assert st.counters["servo/ticks"] > 300 and st.counters["servo/overflows"] == 0, st
    assert "running in the servo" in st.message


def test_a_gains_message_ramps_the_rendered_force_without_a_step(peer: Peer) -> None:
    before, after = reference_device_force(1.0), reference_device_force(4.0)
    jump = np.linalg.norm(after - before)
    assert jump > 0.5
    n0 = len(peer.log())
    peer.pubs["gains"].put(M.encode(M.Gains(("person",), [4.0], [3.0], "fit:test")))
    assert wait_until(lambda: np.allclose(peer.log()[-1, 7:10], after, atol=1e-9), 5.0)
    time.sleep(0.1)
    log = peer.log()[n0:]
    f, t = log[:, 7:10], log[:, 6]
    moving = np.flatnonzero(np.linalg.norm(f - before, axis=1) > 1e-9)
    arrived = np.flatnonzero(np.linalg.norm(f - after, axis=1) < 1e-9)
    ramp = np.arange(moving[0], arrived[0])
    assert len(ramp) > 20, len(ramp)                        # many ticks in between, not a step
    steps = np.linalg.norm(np.diff(f[moving[0] - 1: arrived[0] + 1], axis=0), axis=1)
    dt = np.diff(t[moving[0] - 1: arrived[0] + 1])
    # linear in tick time: each tick moves by at most the jump over gains_ramp_s times its
    # period (the device log's times, which may differ from the servo's by a preempted
    # scheduler thread's delay between the two clock reads: 5 ms of slack), and no tick
    # takes more than 5 % of the jump
    assert np.all(steps <= jump * (dt + 5e-3) / HAPTIC.gains_ramp_s * 1.05 + 1e-9), steps.max()
    assert steps.max() <= 0.05 * jump, (steps.max(), jump)
    assert t[arrived[0]] - t[moving[0]] == pytest.approx(HAPTIC.gains_ramp_s, abs=0.03)
    # the samples come over the bus after the drain thread: on a loaded machine later than
    # the device's own log
    assert wait_until(lambda: peer.samples[-1].gains.source == "fit:test", 5.0)
    with peer.lock:
        ramping = [s for s in peer.samples if s.gains.source == "fit:test (ramping)"]
        last = peer.samples[-1]
    k1 = np.array([s.gains.k1[0] for s in ramping])     # the samples carry each tick's gains
    assert np.all(np.diff(k1) >= 0) and k1[0] >= 1.0 and k1[-1] <= 4.0, k1
    assert np.sum((k1 > 1.0) & (k1 < 4.0)) > 20
    assert last.gains.source == "fit:test" and last.gains.k1[0] == 4.0


def test_stale_state_ramps_the_rendered_force_to_zero(peer: Peer) -> None:
    full = reference_device_force(GAINS.k1[0])
    n0 = len(peer.log())
    peer.send["state"] = False
    assert wait_until(lambda: np.all(peer.log()[-1, 7:10] == 0.0), 5.0)
    time.sleep(0.05)
    log = peer.log()[n0:]
    mags = np.linalg.norm(log[:, 7:10], axis=1)
    full_n = np.linalg.norm(full)
    between = (mags > 1e-6) & (mags < full_n - 1e-6)
    assert between.sum() > 10                               # a ramp, not a step
    # falling at 1/ramp_s of full scale per second of tick time, never faster
    steps = -np.diff(mags)
    dt = np.diff(log[:, 6])
    assert np.all(steps <= full_n * dt / HAPTIC.ramp_s * 1.05 + 1e-9), steps.max()
    with peer.lock:
        flagged = peer.samples[-20:]
    assert all(s.status & Status.WATCHDOG for s in flagged)
    assert all(np.allclose(s.force_n, 0.0) for s in flagged)
    assert wait_until(lambda: any(s.watchdog == M.WATCHDOG_TRIPPED for s in peer.status), 3.0)
    st = [s for s in peer.status if s.watchdog == M.WATCHDOG_TRIPPED][-1]
    assert "stale state" in st.message and st.counters["watchdog/state_stale"] >= 1


def test_samples_come_at_the_servo_rate_contiguous_and_decoded(peer: Peer) -> None:
    with peer.lock:
        peer.samples.clear()
    ticks0 = peer.servo.ticks
    time.sleep(1.0)
    ticks = peer.servo.ticks - ticks0
    time.sleep(0.2)                                         # the last drain reaches the peer
    with peer.lock:
        samples = list(peer.samples)
    seqs = np.array([s.seq for s in samples])
    assert np.all(np.diff(seqs) == 1)                       # none lost on the way
    assert len(samples) >= 0.9 * ticks, (len(samples), ticks)
    t = np.array([s.t for s in samples])
    period = np.median(np.diff(t))
    assert period == pytest.approx(1e-3, rel=0.2)           # one sample per 1 kHz servo tick
    assert all(isinstance(s, M.Sample) and s.f_max == HAPTIC.f_max for s in samples)
