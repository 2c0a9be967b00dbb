"""Haptic device driver tests.

The force clamp, the OpenHaptics ctypes path against a stand-in HD library
(tests/support/peers/fake_hd.c, compiled here with the system cc), the keyboard
device, and the device node on a loopback Zenoh bus (with the stylus mapping of
:mod:`lfh_casadi.loop.stylus`, tested on its own in tests/lfh_casadi/loop).
"""

from __future__ import annotations

import ctypes
import os
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.devices.haptic import OpenHapticsDevice, clamp_force
from drivers.devices.keyboard import KeyboardClosed, KeyboardDevice
from drivers.errors import HdError, HdLibraryNotFound
from lfh_casadi.loop.stylus import StylusMapping, stylus_to_velocity
from tests.support.fake_hd import build_fake_hd  # noqa: E402
from tests.support.net import free_tcp_port as free_port  # noqa: E402
from tests.support.net import wait_until as _wait

pytestmark = pytest.mark.timeout(30)


# ---------------------------------------------------------------- force clamp
# (the stylus mapping itself: tests/lfh_casadi/loop/test_stylus.py)


def test_the_force_clamp_keeps_the_direction_and_zeroes_non_finite_forces() -> None:
    np.testing.assert_allclose(clamp_force([6.0, 8.0, 0.0], 2.0), [1.2, 1.6, 0.0])
    np.testing.assert_allclose(clamp_force([0.3, 0.0, 0.0], 2.0), [0.3, 0.0, 0.0])
    assert np.array_equal(clamp_force([np.inf, 0, 0], 2.0), np.zeros(3))


# ---------------------------------------------------------------- the HD stand-in


@pytest.fixture
def fake_hd(tmp_path: Path) -> Path:
    """The stand-in HD library, compiled into a fresh tmp dir (fresh global state)."""
    return build_fake_hd(tmp_path)


def _fake(lib_path: Path) -> ctypes.CDLL:
    """The test-only calls of the same loaded library (dlopen returns the same handle)."""
    lib = ctypes.CDLL(str(lib_path))
    d3 = ctypes.c_double * 3
    lib.fake_hd_script.argtypes = [d3, d3, d3]
    lib.fake_hd_set_position.argtypes = [ctypes.c_double] * 3
    lib.fake_hd_set_buttons.argtypes = [ctypes.c_int]
    lib.fake_hd_force.argtypes = [d3]
    lib.fake_hd_stats.argtypes = [ctypes.c_double * 5]
    lib.fake_hd_inject_error.argtypes = [ctypes.c_uint]
    lib.fake_hd_fail_init.argtypes = [ctypes.c_int]
    return lib


def _force(lib: ctypes.CDLL) -> np.ndarray:
    out = (ctypes.c_double * 3)()
    lib.fake_hd_force(out)
    return np.array(out[:])


def _stats(lib: ctypes.CDLL) -> dict[str, float]:
    out = (ctypes.c_double * 5)()
    lib.fake_hd_stats(out)
    names = ("ticks", "force_sets", "max_norm", "nonfinite", "enabled")
    return dict(zip(names, out[:], strict=True))


def test_the_servo_callback_runs_at_the_scheduler_rate_and_reads_the_scripted_stylus(
        fake_hd: Path) -> None:
    fake = _fake(fake_hd)
    d3 = ctypes.c_double * 3
    fake.fake_hd_script(d3(10.0, -5.0, 0.0), d3(0.0, 0.0, 30.0), d3(0.0, 0.0, 2.0))
    with OpenHapticsDevice(fake_hd) as dev:
        t0, n0 = time.monotonic(), dev.ticks
        time.sleep(0.5)
        rate = (dev.ticks - n0) / (time.monotonic() - t0)
        assert 300 < rate < 1100, rate   # ~1 kHz scheduler (ticks get lost on a loaded box)
        zs = []
        t_end = time.monotonic() + 0.7              # more than one period of the 2 Hz sine
        while time.monotonic() < t_end:
            r = dev.read()
            assert r.pos_mm[0] == pytest.approx(10.0) and r.pos_mm[1] == pytest.approx(-5.0)
            zs.append(r.pos_mm[2])
            time.sleep(0.003)
        assert max(zs) > 20 and min(zs) < -20     # the scripted sine is seen
        assert _stats(fake)["enabled"] == 1.0     # hdEnable(HD_FORCE_OUTPUT) reached the lib
    assert _stats(fake)["enabled"] == 0.0         # hdDisableDevice on stop


def test_commanded_forces_are_clamped_guarded_and_expire(fake_hd: Path) -> None:
    fake = _fake(fake_hd)
    with OpenHapticsDevice(fake_hd, max_force_n=1.5, force_timeout_s=0.05) as dev:
        dev.command_force([0.3, -0.2, 0.1])
        assert _wait(lambda: np.allclose(_force(fake), [0.3, -0.2, 0.1]))
        dev.command_force([30.0, 40.0, 0.0])
        assert _wait(lambda: np.allclose(_force(fake), [0.9, 1.2, 0.0]))
        dev.command_force([np.nan, 1.0, 0.0])
        assert _wait(lambda: np.allclose(_force(fake), 0.0))
        # the watchdog: a force that is not refreshed drops to zero within the timeout
        dev.command_force([0.0, 1.0, 0.0])
        assert _wait(lambda: _force(fake)[1] == 1.0)
        t_set = time.monotonic()
        assert _wait(lambda: np.allclose(_force(fake), 0.0), timeout_s=1.0, period_s=0.0005)
        expired_after_s = time.monotonic() - t_set
        print(f"haptic: force zero {expired_after_s * 1e3:.1f} ms after the last command")
        assert expired_after_s < 0.05 + 0.02, expired_after_s
    st = _stats(fake)
    assert st["max_norm"] <= 1.5 + 1e-12
    assert st["nonfinite"] == 0                    # never wrote a NaN to the device
    assert np.allclose(_force(fake), 0.0)          # stop renders zero before releasing


def test_a_device_error_in_the_servo_loop_stops_it_with_a_clear_error(fake_hd: Path) -> None:
    fake = _fake(fake_hd)
    with OpenHapticsDevice(fake_hd) as dev:
        fake.fake_hd_inject_error(0x0201)          # HD_EXCEEDED_MAX_FORCE: recoverable
        n = dev.ticks
        assert _wait(lambda: dev.ticks > n + 20)
        assert dev.stats()["force_errors"] >= 1
        fake.fake_hd_inject_error(0x0302)          # HD_COMM_ERROR: fatal
        with pytest.raises(HdError, match="0x0302"):
            assert _wait(lambda: dev.read() is None, timeout_s=1.0)
        n = dev.ticks
        time.sleep(0.05)
        assert dev.ticks == n                      # the callback returned HD_CALLBACK_DONE


def test_init_failures_and_a_missing_library_are_reported(fake_hd: Path, tmp_path: Path) -> None:
    fake = _fake(fake_hd)
    fake.fake_hd_fail_init(1)
    with pytest.raises(HdError, match="hdInitDevice.*HD_COMM_ERROR"):
        OpenHapticsDevice(fake_hd).start()
    fake.fake_hd_fail_init(0)
    with pytest.raises(HdLibraryNotFound, match="LFH_HD_LIB"):
        OpenHapticsDevice(tmp_path / "no-such-libHD.so").start()


# ---------------------------------------------------------------- keyboard


@pytest.mark.timeout(10)
def test_the_keyboard_moves_a_virtual_stylus_and_q_closes_it() -> None:
    r, w = os.pipe()
    dev = KeyboardDevice(fd=r, step_mm=10.0, range_mm=25.0)
    try:
        with dev:
            os.write(w, b"wwwd")
            assert _wait(lambda: dev.keys_read == 4)
            assert dev.read().pos_mm == (10.0, 0.0, -25.0)       # 3 x w clamped at 25 mm
            m = StylusMapping(dead_band_mm=0.0, scale_m_s_per_mm=0.01, max_speed_m_s=10.0)
            np.testing.assert_allclose(stylus_to_velocity(dev.read().pos_mm, m),
                                       [0.25, -0.1, 0.0])
            os.write(w, b" ")
            assert _wait(lambda: dev.read().pos_mm == (0.0, 0.0, 0.0))
            assert not dev.renders_force
            np.testing.assert_allclose(dev.command_force([10.0, 0, 0]), [3.0, 0, 0])
            os.write(w, b"q")
            assert _wait(lambda: dev.keys_read == 6)
            with pytest.raises(KeyboardClosed, match="q"):
                dev.read()
    finally:
        os.close(r)
        os.close(w)


# ---------------------------------------------------------------- the node on the bus


@pytest.mark.timeout(40)
def test_the_device_node_publishes_x_vd_renders_the_force_and_fails_safe(fake_hd: Path) -> None:
    zenoh = pytest.importorskip("zenoh")
    from bridge import messages as M
    from bridge.config import BusSettings, open_session
    from bridge.keys import Keys
    from drivers.devices.node import DeviceNode, DeviceNodeSettings

    fake = _fake(fake_hd)
    fake.fake_hd_set_position(0.0, 0.0, -30.0)    # 25 mm past the band, pushed away
    keys = Keys("hx")
    port = free_port()
    mapping = StylusMapping(scale_m_s_per_mm=0.02, dead_band_mm=5.0)
    settings = DeviceNodeSettings(rate_hz=500.0, mapping=mapping)
    dev = OpenHapticsDevice(fake_hd, max_force_n=2.0, force_timeout_s=0.05)
    node = DeviceNode(keys, dev, settings, BusSettings(listen=port), name="device")
    cmds: list[tuple[float, M.VelocityCommand]] = []
    statuses: list[M.Status] = []
    with node, open_session(BusSettings(connect=(f"tcp/127.0.0.1:{port}",))) as s:
        s.declare_subscriber(keys.cmd_vel.key, lambda smp: cmds.append(
            (time.monotonic(), M.decode_cmd_vel(smp.payload.to_bytes()))))
        s.declare_subscriber(keys.status("device").key, lambda smp: statuses.append(
            M.decode_status(smp.payload.to_bytes())))
        force_pub = s.declare_publisher(keys.force.key)
        assert _wait(lambda: len(cmds) > 200, timeout_s=5.0)
        np.testing.assert_allclose(cmds[-1][1].vel_m_s, [0.5, 0.0, 0.0], atol=1e-9)
        t = [c[0] for c in cmds[-200:]]
        rate = (len(t) - 1) / (t[-1] - t[0])
        assert rate > 300, rate

        # a world force forward -> the stylus is pushed away (-z device), clamped at 2 N
        for _ in range(20):
            force_pub.put(M.encode(M.Force([5.0, 0.0, 0.0], stamp_ns=time.time_ns())))
            time.sleep(0.005)
        assert _wait(lambda: np.allclose(_force(fake), [0.0, 0.0, -2.0]))
        # force messages stop -> zero force within the timeout
        t_last = time.monotonic()
        assert _wait(lambda: np.allclose(_force(fake), 0.0), timeout_s=1.0, period_s=0.0005)
        hold_s = time.monotonic() - t_last
        print(f"haptic node: force zero {hold_s * 1e3:.1f} ms after the last force message")
        assert hold_s < 0.05 + 0.15, hold_s      # timeout + bus delivery of the last force
        assert _stats(fake)["max_norm"] <= 2.0 + 1e-12
        # a force in another frame is refused, never rendered
        force_pub.put(M.encode(M.Force([1.0, 0.0, 0.0], frame_id="map")))
        time.sleep(0.05)
        assert np.allclose(_force(fake), 0.0)

        # the device fails -> one zero command, then silence, and a tripped status
        fake.fake_hd_inject_error(0x0302)
        assert _wait(lambda: node._fault is not None, timeout_s=2.0)
        time.sleep(0.1)
        n = len(cmds)
        assert np.allclose(cmds[-1][1].vel_m_s, 0.0)
        time.sleep(0.2)
        assert len(cmds) == n
        st = node.status()
        assert st.watchdog == M.WATCHDOG_TRIPPED and "0x0302" in st.message
        assert st.counters["dropped/force/frame"] == 1
        assert _wait(lambda: any(x.watchdog == M.WATCHDOG_TRIPPED for x in statuses), 2.0)
        t0 = time.monotonic()
    assert time.monotonic() - t0 < 3.0               # stop does not hang
    del zenoh
