"""The C servo on a device thread: the force loop closes in C, never in Python.

Two runners of ``lfh_servo_hd.h`` (built into the servo's library,
``liblfh_force.so``) tick a :class:`lfh_casadi.loop.servo.Servo` from a C
thread at the device rate:

* :class:`ServoHapticsDevice`: an OpenHaptics device (Geomagic/3D Systems
  Touch). The C side loads the HD library the caller names with ``dlopen``,
  resolves its calls with ``dlsym`` and schedules a C callback with
  ``hdScheduleAsynchronous``; each HD scheduler tick reads the stylus
  (``hdGetDoublev(HD_CURRENT_POSITION)``), runs ``lfh_servo_tick`` and
  renders its force (``hdSetDoublev(HD_CURRENT_FORCE)``) in the same frame.
  The scheduler thread never enters Python, so a Python thread that holds
  the GIL cannot delay a tick.
* :class:`TimedServo`: a C timer thread at ``rate_hz`` (absolute-deadline
  ``clock_nanosleep``, ``SCHED_FIFO`` when the process may use it) for
  stylus sources without a scheduler of their own (keyboard, scripted
  stylus, simulators). Python hands it the stylus with
  :meth:`TimedServo.set_stylus`; the force of the last tick is in
  :meth:`TimedServo.output`.

While a runner runs, it is the servo's one ticking thread: do not call
``Servo.tick`` meanwhile, and close the servo only after stopping the runner.
The Python side feeds the servo (``Servo.set_state`` / ``set_rows`` /
``set_gains``, from any thread) and drains its records (``Servo.drain``).
If that side stalls, the servo's stale-input ramp takes the force to zero on
the device thread (``stale_s``, ``ramp_s`` of
:class:`lfh_casadi.loop.servo.ServoSettings`) while the ticks go on.

Wire format (C boundary)
------------------------
HD calls, types and constants of OpenHaptics 3.x (``hd.h``; the values of
:mod:`drivers.devices.haptic`): ``hdInitDevice``, ``hdEnable``,
``hdScheduleAsynchronous``, ``hdStartScheduler``, ``hdBeginFrame``,
``hdGetDoublev``, ``hdGetIntegerv`` (optional), ``hdSetDoublev``,
``hdEndFrame``, ``hdGetError``, ``hdUnschedule``, ``hdStopScheduler``,
``hdDisableDevice``. Address form: the library path
(``/opt/OpenHaptics/lib/libHD.so``; default ``$LFH_HD_LIB`` or ``libHD.so``)
plus the device name (``None`` = the default device). Frames and units:
the stylus in the OpenHaptics device frame [mm], the force in the device
frame [N] (the servo maps them, ``lfh_servo.h``); times are
``time.monotonic()`` seconds (the servo's clock).
"""

from __future__ import annotations

import ctypes
import math
import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.devices.haptic import HD_ERROR_NAMES, HD_LIB_DEFAULT, HD_LIB_ENV, StylusReading
from drivers.errors import HdError, HdLibraryNotFound
from lfh_casadi.errors import ValidationError
from lfh_casadi.loop.servo import Servo
from lfh_casadi.qp.status import BY_VALUE, Status

_PTR = ctypes.c_void_p
_ERR_LEN = 512


class _CStats(ctypes.Structure):
    """``lfh_servo_io_stats`` of ``lfh_servo_hd.h``."""

    _fields_ = [(n, ctypes.c_double) for n in (
        "ticks", "missed", "max_period_s", "force_errors", "fault", "realtime", "last_t",
        "buttons")]


class _COutput(ctypes.Structure):
    """``lfh_servo_io_output`` of ``lfh_servo_hd.h``."""

    _fields_ = [("tick", ctypes.c_double), ("t", ctypes.c_double),
                ("stylus_mm", ctypes.c_double * 3), ("force_n", ctypes.c_double * 3),
                ("status", ctypes.c_double)]


@dataclass(frozen=True)
class RunnerStats:
    """Counters of a servo runner.

    Attributes
    ----------
    ticks
        Servo ticks run.
    missed
        Ticks missed: a period longer than 1.5 nominal periods counts
        ``round(period / nominal) - 1``.
    max_period_s
        Longest period between two ticks [s].
    force_errors
        Recoverable HD force errors (``0x02xx``; OpenHaptics only).
    fault
        The HD error code that ended the servo callback (0: none).
    realtime
        Whether the tick thread runs ``SCHED_FIFO`` (None: not known yet).
    buttons
        HD button mask of the last tick.
    """

    ticks: int
    missed: int
    max_period_s: float
    force_errors: int
    fault: int
    realtime: bool | None
    buttons: int


@dataclass(frozen=True)
class TickOutput:
    """What the last tick did (a consistent set).

    Attributes
    ----------
    tick
        Runner tick counter, from 1 (0: no tick yet).
    t
        Tick time [s, ``time.monotonic()``].
    stylus_mm
        (3,) stylus, device frame [mm].
    force_n
        (3,) force rendered, device frame [N].
    status
        The servo's status bits.
    """

    tick: int
    t: float
    stylus_mm: np.ndarray
    force_n: np.ndarray
    status: Status


def _declare(lib: ctypes.CDLL, prefix: str) -> None:
    for name, (res, args) in {
        f"{prefix}_stats": (None, [_PTR, _PTR]),
        f"{prefix}_output": (None, [_PTR, _PTR]),
    }.items():
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = res, args


def _servo_lib(servo: Servo) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(servo.library))  # the handle the servo already loaded
    if not hasattr(lib, "lfh_servo_hd_open"):
        raise ValidationError("library", f"{servo.library} has no device runners "
                                         "(lfh_servo_hd.c); rebuild it")
    return lib


class _Runner:
    """What both runners share: the servo, its library, stats and output."""

    _prefix = ""

    def __init__(self, servo: Servo) -> None:
        if not isinstance(servo, Servo):
            raise ValidationError("servo", f"expected a lfh_casadi.loop.servo.Servo, "
                                           f"got {type(servo).__name__}")
        self.servo = servo
        self._lib = _servo_lib(servo)
        _declare(self._lib, self._prefix)
        self._h: int | None = None
        self._stats_buf = _CStats()
        self._out_buf = _COutput()

    def __enter__(self) -> Any:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def stop(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    @property
    def running(self) -> bool:
        """Whether the runner's thread is ticking the servo."""
        return self._h is not None

    def _c_stats(self) -> _CStats:
        if self._h is not None:
            getattr(self._lib, f"{self._prefix}_stats")(self._h, ctypes.byref(self._stats_buf))
        return self._stats_buf

    def runner_stats(self) -> RunnerStats:
        """Return the counters (the last ones seen once stopped)."""
        s = self._c_stats()
        return RunnerStats(int(s.ticks), int(s.missed), float(s.max_period_s),
                           int(s.force_errors), int(s.fault),
                           None if s.realtime < 0 else bool(s.realtime), int(s.buttons))

    def stats(self) -> dict[str, float]:
        """Counters for a node's status: ``ticks``, ``missed``, ``max_period_ms``, ...."""
        s = self.runner_stats()
        return {"ticks": float(s.ticks), "missed": float(s.missed),
                "max_period_ms": 1e3 * s.max_period_s, "force_errors": float(s.force_errors),
                "realtime": float(bool(s.realtime))}

    def output(self) -> TickOutput:
        """Return what the last tick did (stylus, force, status)."""
        if self._h is not None:
            getattr(self._lib, f"{self._prefix}_output")(self._h, ctypes.byref(self._out_buf))
        o = self._out_buf
        return TickOutput(int(o.tick), float(o.t), np.array(o.stylus_mm[:]),
                          np.array(o.force_n[:]), BY_VALUE[int(o.status) & 127])

    def read(self) -> StylusReading:
        """Return the stylus of the last tick (with the buttons of :meth:`runner_stats`)."""
        o = self.output()
        return StylusReading((float(o.stylus_mm[0]), float(o.stylus_mm[1]),
                              float(o.stylus_mm[2])), self.runner_stats().buttons, o.t)


class ServoHapticsDevice(_Runner):
    """An OpenHaptics device whose servo callback is the C servo (see the module docstring).

    Parameters
    ----------
    servo
        The servo to tick (configured and fed by the caller; it outlives the device).
    lib_path
        The HD library (default ``$LFH_HD_LIB`` or ``libHD.so``).
    device_name
        Device configuration name; ``None`` = ``HD_DEFAULT_DEVICE``.
    rate_hz
        The HD scheduler's nominal rate, for the missed-tick count (a Touch: 1000).
    start_timeout_s
        How long :meth:`start` waits for the first servo tick [s].

    Raises
    ------
    ValidationError
        If the servo's library has no runners or an argument is out of range.
    """

    _prefix = "lfh_servo_hd"

    def __init__(self, servo: Servo, lib_path: str | os.PathLike[str] | None = None,
                 device_name: str | None = None, rate_hz: float = 1000.0,
                 start_timeout_s: float = 2.0) -> None:
        super().__init__(servo)
        self.lib_path = lib_path
        self.device_name = device_name
        self.rate_hz = _rate(rate_hz)
        if not (isinstance(start_timeout_s, (int, float)) and start_timeout_s > 0):
            raise ValidationError("start_timeout_s", f"expected a time > 0 s, "
                                                     f"got {start_timeout_s!r}")
        self.start_timeout_s = float(start_timeout_s)
        lib = self._lib
        lib.lfh_servo_hd_open.restype = _PTR
        lib.lfh_servo_hd_open.argtypes = [ctypes.c_char_p, _PTR, ctypes.c_double,
                                          ctypes.c_char_p, ctypes.c_size_t]
        lib.lfh_servo_hd_start.restype = ctypes.c_long
        lib.lfh_servo_hd_start.argtypes = [_PTR, ctypes.c_char_p, ctypes.c_char_p,
                                           ctypes.c_size_t]
        lib.lfh_servo_hd_stop.restype = None
        lib.lfh_servo_hd_stop.argtypes = [_PTR]
        lib.lfh_servo_hd_close.restype = None
        lib.lfh_servo_hd_close.argtypes = [_PTR]

    def __repr__(self) -> str:
        return f"ServoHapticsDevice(lib={self.lib_path!r}, device={self.device_name!r})"

    def start(self) -> None:
        """Load the HD library, open the device and start the C servo callback.

        Raises
        ------
        HdLibraryNotFound
            If the library cannot be loaded or lacks an HD call.
        HdError
            If the device cannot be opened, the scheduler fails or no tick
            comes within ``start_timeout_s``.
        """
        if self._h is not None:
            return
        name = str(self.lib_path) if self.lib_path is not None else os.environ.get(
            HD_LIB_ENV, HD_LIB_DEFAULT)
        err = ctypes.create_string_buffer(_ERR_LEN)
        h = self._lib.lfh_servo_hd_open(name.encode(), self.servo.handle, self.rate_hz,
                                        err, _ERR_LEN)
        if not h:
            msg = err.value.decode(errors="replace")
            raise HdLibraryNotFound(name, msg.removeprefix(f"{name}: "))
        dev = self.device_name.encode() if self.device_name else None
        code = int(self._lib.lfh_servo_hd_start(h, dev, err, _ERR_LEN))
        if code != 0:
            self._lib.lfh_servo_hd_close(h)
            call, _, text = err.value.decode(errors="replace").partition(": ")
            raise HdError(call, code & 0xFFFFFFFF, 0, HD_ERROR_NAMES.get(code, text))
        self._h = h
        deadline = time.monotonic() + self.start_timeout_s
        while self._c_stats().ticks < 1 and not self._c_stats().fault:
            if time.monotonic() > deadline:
                self.stop()
                raise HdError("hdStartScheduler", 0, 0,
                              f"(no servo tick within {self.start_timeout_s:.1f} s)")
            time.sleep(0.001)
        fault = int(self._c_stats().fault)
        if fault:
            self.stop()
            raise HdError("servo frame", fault, 0, HD_ERROR_NAMES.get(fault, ""))

    def stop(self) -> None:
        """Render zero for a few ticks, stop the scheduler, release the device (idempotent)."""
        h, self._h = self._h, None
        if h is not None:
            self._lib.lfh_servo_hd_stats(h, ctypes.byref(self._stats_buf))
            self._lib.lfh_servo_hd_output(h, ctypes.byref(self._out_buf))
            self._lib.lfh_servo_hd_close(h)

    def read(self) -> StylusReading:
        """Return the stylus of the last tick.

        Raises
        ------
        HdError
            If the servo callback ended on a device error.
        """
        fault = int(self._c_stats().fault)
        if fault:
            raise HdError("servo frame", fault, 0, HD_ERROR_NAMES.get(fault, ""))
        return super().read()


class TimedServo(_Runner):
    """The C servo on a C timer thread at ``rate_hz`` (see the module docstring).

    Parameters
    ----------
    servo
        The servo to tick (configured and fed by the caller; it outlives the runner).
    rate_hz
        Tick rate [Hz], in (0, 10000].
    rt_priority
        ``SCHED_FIFO`` priority of the thread (1..99) when permitted, 0: the
        default policy. Whether it got it: :meth:`runner_stats` ``realtime``.
    initial_mm
        (3,) stylus before the first :meth:`set_stylus` [mm, device frame]
        (default: the mapping's neutral point, i.e. no command).
    spin_us
        Busy-wait the last ``spin_us`` microseconds before each tick instead
        of sleeping (0, the default: sleep the whole period). A thread that
        sleeps through the period wakes up late by the idle CPU's exit
        latency, on a virtual machine sometimes by a whole period (a missed
        tick); the tail keeps the CPU awake for the deadline at the cost of
        ``spin_us * rate_hz * 1e-6`` of a CPU. At most one period.
    """

    _prefix = "lfh_servo_timer"

    def __init__(self, servo: Servo, rate_hz: float = 1000.0, rt_priority: int = 80,
                 initial_mm: Any = None, spin_us: float = 0.0) -> None:
        super().__init__(servo)
        self.rate_hz = _rate(rate_hz)
        if not (isinstance(rt_priority, int) and 0 <= rt_priority <= 99):
            raise ValidationError("rt_priority", f"expected 0 (none) or 1..99, "
                                                 f"got {rt_priority!r}")
        self.rt_priority = rt_priority
        period_us = 1e6 / self.rate_hz
        if not (isinstance(spin_us, (int, float)) and math.isfinite(spin_us)
                and 0.0 <= spin_us <= period_us):
            raise ValidationError("spin_us", f"expected a busy tail in [0, {period_us:g}] us "
                                             f"(one period at {self.rate_hz:g} Hz), "
                                             f"got {spin_us!r}")
        self.spin_us = float(spin_us)
        p = servo.mapping.neutral_mm if initial_mm is None else initial_mm
        self._initial = _stylus(p)
        self._stylus = np.zeros(3)
        self._p_stylus = ctypes.c_void_p(self._stylus.ctypes.data)
        lib = self._lib
        lib.lfh_servo_timer_start.restype = _PTR
        lib.lfh_servo_timer_start.argtypes = [_PTR, ctypes.c_double, ctypes.c_int, _PTR,
                                              ctypes.c_char_p, ctypes.c_size_t]
        lib.lfh_servo_timer_set_stylus.restype = None
        lib.lfh_servo_timer_set_stylus.argtypes = [_PTR, _PTR]
        lib.lfh_servo_timer_stop.restype = None
        lib.lfh_servo_timer_stop.argtypes = [_PTR]
        lib.lfh_servo_timer_set_spin.restype = ctypes.c_int
        lib.lfh_servo_timer_set_spin.argtypes = [_PTR, ctypes.c_double]

    def __repr__(self) -> str:
        return (f"TimedServo(rate_hz={self.rate_hz}, rt_priority={self.rt_priority}, "
                f"spin_us={self.spin_us})")

    def start(self) -> None:
        """Start the timer thread (idempotent).

        Raises
        ------
        ValidationError
            If the thread cannot be started (the C side's message).
        """
        if self._h is not None:
            return
        err = ctypes.create_string_buffer(_ERR_LEN)
        h = self._lib.lfh_servo_timer_start(self.servo.handle, self.rate_hz, self.rt_priority,
                                            self._initial.ctypes.data, err, _ERR_LEN)
        if not h:
            field, _, msg = err.value.decode(errors="replace").partition(": ")
            raise ValidationError(field or "timer", msg)
        self._h = h
        if self.spin_us > 0 and self._lib.lfh_servo_timer_set_spin(h, self.spin_us * 1e-6):
            self.stop()
            raise ValidationError("spin_us", f"the timer refused a busy tail of "
                                             f"{self.spin_us:g} us")

    def stop(self) -> None:
        """Stop and join the timer thread (idempotent)."""
        h, self._h = self._h, None
        if h is not None:
            self._lib.lfh_servo_timer_stats(h, ctypes.byref(self._stats_buf))
            self._lib.lfh_servo_timer_output(h, ctypes.byref(self._out_buf))
            self._lib.lfh_servo_timer_stop(h)

    def set_stylus(self, stylus_mm: Any) -> None:
        """Hand the stylus position [mm, device frame] to the timer thread (any thread).

        A non-finite position is taken; its ticks give zero force and ``BAD_INPUT``.

        Raises
        ------
        ValidationError
            If it is not 3 numbers, or the runner is not started.
        """
        if self._h is None:
            raise ValidationError("timer", "start() the runner before set_stylus()")
        self._stylus[...] = _stylus(stylus_mm)
        self._lib.lfh_servo_timer_set_stylus(self._h, self._p_stylus)


def _rate(rate_hz: float) -> float:
    if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz)
            and 0 < rate_hz <= 10000):
        raise ValidationError("rate_hz", f"expected a rate in (0, 10000] Hz, got {rate_hz!r}")
    return float(rate_hz)


def _stylus(p: Any) -> np.ndarray:
    try:
        v = np.asarray(p, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ValidationError("stylus_mm", f"expected 3 numbers [mm], got {p!r}") from None
    if v.shape != (3,):
        raise ValidationError("stylus_mm", f"expected 3 numbers [mm], got shape {v.shape}")
    return np.ascontiguousarray(v)
