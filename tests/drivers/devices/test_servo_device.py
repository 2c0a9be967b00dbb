"""The C servo on the device thread (``lfh_servo_hd.h``, :mod:`drivers.devices.servo_device`).

Against the stand-in HD library (tests/support/peers/fake_hd.c, compiled
here), whose scheduler thread logs every tick on its own: the position it
handed out and the force it was given.  The device's rendered force is held
against the servo's own record of that tick; the scheduler's rate is held
while a Python thread holds the GIL (with the Python ctypes callback of
:class:`drivers.devices.haptic.OpenHapticsDevice` as the control that
shows the GIL is really held); the stale ramp is held against its closed
form when the Python feeder stops; the runners' hand-offs run under
ThreadSanitizer (``servo_hd_tsan.c``).
"""

from __future__ import annotations

import ctypes
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.devices.haptic import OpenHapticsDevice
from drivers.devices.servo_device import ServoHapticsDevice, TimedServo
from drivers.errors import HdError, HdLibraryNotFound
from lfh_casadi.constraints.rows import ConstraintSet
from lfh_casadi.errors import ValidationError
from lfh_casadi.loop.servo import Servo, ServoSettings
from lfh_casadi.loop.stylus import StylusMapping
from lfh_casadi.qp.status import Status
from tests.support.fake_hd import FAKE_HD_C, build_fake_hd

CC = shutil.which("cc") or shutil.which("gcc")
pytestmark = [pytest.mark.skipif(CC is None, reason="no C compiler"), pytest.mark.timeout(60)]

D, M = 3, 4
SETTINGS = ServoSettings(dim=D, m_max=M, k_f=1.0, f_max=5.0, dt_ref=0.5, stale_s=0.05,
                         ramp_s=0.1, ring_capacity=1 << 14)
MAPPING = StylusMapping()      # world x = -device z: pushing the stylus away flies forward
LOG_FIELDS = 12                # FAKE_HD_LOG_FIELDS
WALL = ConstraintSet(np.array([0.05]), np.array([[-1.0, 0.0, 0.0]]), np.zeros((1, D, D)),
                     np.array([0]))


@pytest.fixture(scope="module")
def library() -> Path:
    from lfh_casadi.qp import backend_c

    return backend_c.build_cached(D, M)


@pytest.fixture
def fake_hd(tmp_path: Path) -> Path:
    """The stand-in HD library, compiled into a fresh tmp dir (fresh global state)."""
    return build_fake_hd(tmp_path)


def _fake(path: Path) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(path))
    d3 = ctypes.c_double * 3
    lib.fake_hd_script.argtypes = [d3, d3, d3]
    lib.fake_hd_set_position.argtypes = [ctypes.c_double] * 3
    lib.fake_hd_force.argtypes = [d3]
    lib.fake_hd_inject_error.argtypes = [ctypes.c_uint]
    lib.fake_hd_fail_init.argtypes = [ctypes.c_int]
    lib.fake_hd_set_realtime.argtypes = [ctypes.c_int]
    lib.fake_hd_log_start.argtypes = [ctypes.c_long]
    lib.fake_hd_log_read.argtypes = [ctypes.c_void_p, ctypes.c_long]
    lib.fake_hd_log_read.restype = ctypes.c_long
    lib.fake_hd_set_realtime(80)
    assert lib.fake_hd_log_start(1 << 16) == 0
    return lib


def _log(fake: ctypes.CDLL) -> np.ndarray:
    """The fake scheduler's ticks: (n, 12) = t0, t1, t_pos, pos(3), t_force, force(3), sets, 0."""
    out = np.zeros((1 << 16, LOG_FIELDS))
    n = fake.fake_hd_log_read(out.ctypes.data, out.shape[0])
    return out[:n]


def _force(fake: ctypes.CDLL) -> np.ndarray:
    out = (ctypes.c_double * 3)()
    fake.fake_hd_force(out)
    return np.array(out[:])


class Feeder:
    """A Python thread that hands the servo a still drone and a wall at ``rate_hz``."""

    def __init__(self, servo: Servo, rate_hz: float = 200.0) -> None:
        self.servo, self.period = servo, 1.0 / rate_hz
        self.last_stamp = -np.inf
        self._stop = threading.Event()
        self._feed()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _feed(self) -> None:
        now = time.monotonic()
        self.servo.set_state(np.zeros(D), np.zeros(D), now)
        self.servo.set_rows(WALL, now, np.zeros(D))
        self.last_stamp = now

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            self._feed()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


def test_the_force_the_device_renders_is_the_servos_record_of_that_tick(
        library: Path, fake_hd: Path) -> None:
    fake = _fake(fake_hd)
    d3 = ctypes.c_double * 3
    fake.fake_hd_script(d3(4.0, 1.0, -28.0), d3(6.0, 0.0, 12.0), d3(2.0, 0.0, 3.0))
    with Servo(SETTINGS, MAPPING, library=library) as servo:
        feeder = Feeder(servo)
        try:
            with ServoHapticsDevice(servo, fake_hd) as dev:
                time.sleep(0.4)
                assert dev.runner_stats().realtime in (True, False)
        finally:
            feeder.stop()
        rec = servo.drain()
    log = _log(fake)
    rendered = log[log[:, 10] == 1]          # ticks in which the callback set a force
    n = len(rec)
    assert n > 300 and len(rendered) >= n
    # tick k of the device is record k of the servo: the same stylus, the same force
    np.testing.assert_array_equal(rendered[:n, 3:6], rec["stylus_mm"])
    np.testing.assert_array_equal(rendered[:n, 7:10], rec["force_device"])
    # the position read and the force set are in one frame: microseconds apart
    assert np.all(rendered[:n, 6] - rendered[:n, 2] < 5e-3)
    assert np.median(rendered[:n, 6] - rendered[:n, 2]) < 2e-4
    # the force is the wall's: it varies with the stylus and pushes back (device +z)
    fz = rec["force_device"][:, 2]
    assert fz.max() > 0.5 and np.ptp(fz) > 0.1 and np.all(fz >= -1e-12)
    # stop rendered zero in the ticks after the last record, then released the device
    assert np.all(rendered[n:, 7:10] == 0.0) and np.array_equal(_force(fake), np.zeros(3))


def _busy_with_the_gil(seconds: float) -> tuple[float, float]:
    """Hold the GIL in a Python thread for ``seconds`` (switch interval 0.5 s); its window."""
    window: list[float] = []

    def spin() -> None:
        window.append(time.monotonic())
        end = window[0] + seconds
        while time.monotonic() < end:
            pass
        window.append(time.monotonic())

    old = sys.getswitchinterval()
    sys.setswitchinterval(0.5)
    try:
        t = threading.Thread(target=spin)
        t.start()
        t.join()
    finally:
        sys.setswitchinterval(old)
    return window[0], window[1]


def _ticks_in(log: np.ndarray, t0: float, t1: float) -> np.ndarray:
    return log[(log[:, 0] >= t0) & (log[:, 0] <= t1), 0]


def test_the_scheduler_thread_keeps_its_rate_while_a_python_thread_holds_the_gil(
        library: Path, fake_hd: Path, tmp_path: Path) -> None:
    fake = _fake(fake_hd)
    fake.fake_hd_set_position(0.0, 0.0, -30.0)
    with Servo(SETTINGS, MAPPING, library=library) as servo:
        with ServoHapticsDevice(servo, fake_hd) as dev:
            t0, t1 = _busy_with_the_gil(1.2)
            stats = dev.runner_stats()
    ticks = _ticks_in(_log(fake), t0, t1)
    # no tick waited for the GIL (a switch interval, 0.5 s: the control below); a loaded
    # machine may still delay the scheduler thread by milliseconds (614 of 1200 ticks once)
    assert len(ticks) >= 0.5 * 1000 * (t1 - t0)
    assert np.diff(ticks).max() < 0.1
    assert stats.ticks >= len(ticks)
    # control: the Python ctypes callback in the same situation waits for the GIL
    other = tmp_path / "control"
    other.mkdir()
    ctrl_path = other / "libfakehd.so"
    shutil.copy(fake_hd, ctrl_path)
    ctrl = _fake(ctrl_path)
    with OpenHapticsDevice(ctrl_path):
        c0, c1 = _busy_with_the_gil(1.2)
    cticks = _ticks_in(_log(ctrl), c0, c1)
    assert np.diff(np.r_[c0, cticks]).max() > 0.3     # a tick waited a switch interval


def test_stale_inputs_ramp_the_force_to_zero_on_the_device_when_the_feeder_stops(
        library: Path, fake_hd: Path) -> None:
    fake = _fake(fake_hd)
    fake.fake_hd_set_position(0.0, 0.0, -30.0)    # 25 mm past the band, towards the wall
    with Servo(SETTINGS, MAPPING, library=library) as servo:
        feeder = Feeder(servo)
        with ServoHapticsDevice(servo, fake_hd) as dev:
            time.sleep(0.15)
            f_fresh = _force(fake)
            feeder.stop()
            last = feeder.last_stamp
            time.sleep(SETTINGS.stale_s + SETTINGS.ramp_s + 0.1)
            assert np.array_equal(_force(fake), np.zeros(3))
            assert dev.output().status & Status.WATCHDOG
            ticking = dev.runner_stats().ticks
            time.sleep(0.05)
            assert dev.runner_stats().ticks > ticking + 20     # the ticks go on
    # closed form: k_f (u_cbf - u_ref) on the wall, device frame (+z)
    u_ref = 0.02 * 25.0 / SETTINGS.dt_ref
    np.testing.assert_allclose(f_fresh, [0.0, 0.0, u_ref - 0.05], atol=1e-9)
    log = _log(fake)
    t, fz = log[:, 6], log[:, 9]
    stale_from = last + SETTINGS.stale_s
    after = t > stale_from
    # scale(t) = 1 - (t - t_fresh) / ramp_s from the last fresh tick t_fresh on (lfh_servo.h
    # step 7: each tick takes dt / ramp_s off); the log's times are the device's, µs later
    t_fresh = t[t <= stale_from].max()
    expected = f_fresh[2] * np.clip(1.0 - (t[after] - t_fresh) / SETTINGS.ramp_s, 0.0, 1.0)
    slope = f_fresh[2] / SETTINGS.ramp_s
    assert after.sum() > 100
    assert np.all(np.abs(fz[after] - expected) <= slope * 0.001 + 1e-9)
    assert np.all(np.diff(fz[after]) <= 1e-12)           # it only falls
    assert np.allclose(fz[(t > last) & (t < stale_from - 0.002)], f_fresh[2])


def test_hd_errors_a_missing_library_and_missing_calls_are_reported(
        library: Path, fake_hd: Path, tmp_path: Path) -> None:
    fake = _fake(fake_hd)
    with Servo(SETTINGS, MAPPING, library=library) as servo:
        with pytest.raises(HdLibraryNotFound, match="no-such-libHD"):
            ServoHapticsDevice(servo, tmp_path / "no-such-libHD.so").start()
        with pytest.raises(HdLibraryNotFound, match="does not export hdInitDevice"):
            ServoHapticsDevice(servo, library).start()      # a library, but not libHD
        fake.fake_hd_fail_init(1)
        with pytest.raises(HdError) as info:
            ServoHapticsDevice(servo, fake_hd).start()
        assert info.value.code == 0x0302 and info.value.call == "hdInitDevice"
        fake.fake_hd_fail_init(0)
        with ServoHapticsDevice(servo, fake_hd) as dev:
            fake.fake_hd_inject_error(0x0201)            # HD_EXCEEDED_MAX_FORCE: counted
            time.sleep(0.02)
            assert dev.runner_stats().force_errors == 1 and dev.read() is not None
            fake.fake_hd_inject_error(0x0302)            # HD_COMM_ERROR: the callback ends
            time.sleep(0.02)
            with pytest.raises(HdError, match="0x0302"):
                dev.read()
            ticks = dev.runner_stats().ticks
            time.sleep(0.02)
            assert dev.runner_stats().ticks == ticks
        with pytest.raises(ValidationError, match="rate_hz"):
            ServoHapticsDevice(servo, fake_hd, rate_hz=0.0)


def test_the_timer_thread_ticks_at_its_rate_with_the_stylus_python_hands_it(
        library: Path) -> None:
    with Servo(SETTINGS, MAPPING, library=library) as servo:
        feeder = Feeder(servo)
        try:
            with TimedServo(servo, rate_hz=500.0) as tm:
                time.sleep(0.1)
                assert np.array_equal(tm.output().force_n, np.zeros(3))   # neutral: no force
                tm.set_stylus([0.0, 0.0, -30.0])
                time.sleep(0.05)
                out = tm.output()
                t0, n0 = time.monotonic(), tm.runner_stats().ticks
                time.sleep(0.4)
                rate = (tm.runner_stats().ticks - n0) / (time.monotonic() - t0)
                with pytest.raises(ValidationError, match="stylus_mm"):
                    tm.set_stylus([1.0, 2.0])
        finally:
            feeder.stop()
        rec = servo.drain()
    assert 400 < rate < 560
    np.testing.assert_array_equal(out.stylus_mm, [0.0, 0.0, -30.0])
    np.testing.assert_allclose(out.force_n, [0.0, 0.0, 0.02 * 25.0 / 0.5 - 0.05], atol=1e-9)
    mine = rec[rec["tick"] == out.tick - 1]              # runner ticks count from 1
    np.testing.assert_array_equal(mine["force_device"][0], out.force_n)
    assert not tm.running
    with pytest.raises(ValidationError, match="start"):
        tm.set_stylus([0.0, 0.0, 0.0])


def test_the_timer_threads_busy_tail_spins_before_each_tick_and_keeps_the_rate(
        library: Path) -> None:
    """A busy tail costs CPU (the thread does spin) and changes nothing else."""
    def run(spin_us: float) -> tuple[float, float]:
        with Servo(SETTINGS, MAPPING, library=library) as servo:
            with TimedServo(servo, rate_hz=1000.0, rt_priority=0, spin_us=spin_us) as tm:
                time.sleep(0.05)
                c0, t0, n0 = time.process_time(), time.monotonic(), tm.runner_stats().ticks
                time.sleep(0.5)
                cpu = (time.process_time() - c0) / (time.monotonic() - t0)
                rate = (tm.runner_stats().ticks - n0) / (time.monotonic() - t0)
            servo.drain()
        return cpu, rate

    cpu0, rate0 = run(0.0)
    cpu1, rate1 = run(600.0)
    assert 900 < rate0 < 1100 and 900 < rate1 < 1100
    assert cpu1 > 0.25 and cpu1 > 2 * cpu0          # 60 % of a CPU asked, a sleeper uses little
    with Servo(SETTINGS, MAPPING, library=library) as servo:
        for bad in (-1.0, 1000.5, float("nan")):
            with pytest.raises(ValidationError, match="spin_us"):
                TimedServo(servo, rate_hz=1000.0, spin_us=bad)
        assert "spin_us=0.0" in repr(TimedServo(servo, rate_hz=1000.0))


def test_the_runners_hand_offs_are_race_free_under_tsan(library: Path, tmp_path: Path) -> None:
    from lfh_casadi.qp import codegen

    pkg = library.parent
    probe = tmp_path / "probe.c"
    probe.write_text("int main(void) { return 0; }\n")
    ok = subprocess.run([CC, "-fsanitize=thread", str(probe), "-o", str(tmp_path / "probe")],
                        capture_output=True, text=True)
    if ok.returncode != 0 or subprocess.run([str(tmp_path / "probe")]).returncode != 0:
        pytest.skip(f"{CC} cannot build with -fsanitize=thread: {ok.stderr.strip()[:200]}")
    inc = [f"-I{pkg}", f"-I{pkg / 'daqp' / 'include'}"]
    qp_obj = tmp_path / "qp.o"      # number crunching of one thread: not instrumented
    subprocess.run([CC, "-std=gnu11", "-O2", "-c", *inc, str(next(pkg.glob("lfh_force_rm_*.c"))),
                    "-o", str(qp_obj)], check=True, capture_output=True)
    # the stand-in HD library is not instrumented (its own globals are its business;
    # its mutexes still order the hand-over of the callback, ThreadSanitizer intercepts them)
    fake = tmp_path / "libfakehd.so"
    subprocess.run([CC, "-shared", "-fPIC", "-O1", "-pthread", "-o", str(fake), str(FAKE_HD_C),
                    "-lm"], check=True, capture_output=True)
    exe = tmp_path / "servo_hd_tsan"
    build = subprocess.run(
        [CC, "-std=gnu11", "-O1", "-g", "-fsanitize=thread", "-Wall", *inc,
         str(Path(__file__).parent / "servo_hd_tsan.c"), str(pkg / "lfh_servo_hd.c"),
         str(pkg / "lfh_servo.c"), str(pkg / "lfh_force.c"), str(qp_obj), "-o", str(exe),
         *codegen.WRAP_FLAGS[:3], str(pkg / "daqp" / "lib" / "libdaqpstat.a"), "-lm", "-ldl",
         "-pthread"], capture_output=True, text=True)
    assert build.returncode == 0, build.stderr
    run = subprocess.run([str(exe), str(fake), "2"], capture_output=True, text=True, timeout=120,
                         env={"TSAN_OPTIONS": "halt_on_error=1 exitcode=66"})
    out = run.stdout + run.stderr
    assert "ThreadSanitizer" not in out, out[-4000:]
    assert run.returncode == 0, out[-4000:]
    counts = {k: float(v) for k, v in re.findall(r"(\w+) ([\d.]+)", run.stdout.splitlines()[0])}
    assert counts["hd_ticks"] > 1000 and counts["timer_ticks"] > 1000 and counts["reads"] > 1000
    assert counts["torn"] == 0 and counts["back"] == 0 and counts["fault"] == 0
