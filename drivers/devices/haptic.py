"""Haptic devices: the stylus as a velocity command, the CBF force on the hand.

Interface
---------
:class:`HapticDevice` is what the device node (:mod:`drivers.devices.node`)
needs: :meth:`~HapticDevice.read` gives the stylus position [mm] and buttons,
:meth:`~HapticDevice.command_force` sets the force [N] to render. Both are in
the **device frame** of OpenHaptics: origin at the centre of the calibrated
workspace, **x to the operator's right, y up, z towards the operator**
(right-handed), positions in millimetres, forces in newtons. Every device
clamps the commanded force to its ``max_force_n`` (norm), renders zero for a
non-finite command, and falls back to zero force when no command arrived for
``force_timeout_s`` (the force watchdog, run at the servo rate).

Implementations: :class:`OpenHapticsDevice` (a Geomagic/3D Systems Touch
through the OpenHaptics HD C library, loaded with ctypes) and
:class:`drivers.devices.keyboard.KeyboardDevice` (a terminal, no force).

Wire format (C boundary)
------------------------
:class:`OpenHapticsDevice` loads ``libHD.so`` (the path is configurable:
argument, ``LFH_HD_LIB``, else the loader's search path) and calls the HD API
as a C program would: ``hdInitDevice(HD_DEFAULT_DEVICE)``,
``hdEnable(HD_FORCE_OUTPUT)``, ``hdScheduleAsynchronous(servo, NULL,
HD_DEFAULT_SCHEDULER_PRIORITY)`` and ``hdStartScheduler()``. The servo
callback runs on the HD scheduler thread at its rate (1 kHz on a Touch):
``hdBeginFrame``, ``hdGetDoublev(HD_CURRENT_POSITION)``,
``hdGetIntegerv(HD_CURRENT_BUTTONS)``, ``hdSetDoublev(HD_CURRENT_FORCE)``,
``hdEndFrame``, then ``hdGetError``. Force errors (``0x02xx``, e.g.
``HD_EXCEEDED_MAX_FORCE``) are counted and the loop goes on; any other error
stops the callback and :meth:`~OpenHapticsDevice.read` raises
:class:`~drivers.errors.HdError`. Address form: the library path
(``/opt/OpenHaptics/lib/libHD.so``) plus the device name (``None`` = the
default device, ``"Default Device"`` in Touch Setup).

Mapping
-------
:func:`lfh_casadi.loop.stylus.stylus_to_velocity` is the one place where a
stylus position becomes ``x_vd`` (neutral point, dead band, axis map, scale,
speed limit) and :func:`lfh_casadi.loop.stylus.force_to_device` the inverse
path for the force; :func:`clamp_force` is the devices' force clamp.
"""

from __future__ import annotations

import abc
import ctypes
import logging
import math
import os
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drivers.errors import HdError, HdLibraryNotFound
from lfh_casadi.checks import finite_number as _finite

log = logging.getLogger(__name__)

# ---------------------------------------------------------------- HD API constants
# (values of hdDefines.h / hdScheduler.h, OpenHaptics 3.x)

HD_SUCCESS = 0x0000
HD_CURRENT_BUTTONS = 0x2000
HD_CURRENT_POSITION = 0x2050
HD_CURRENT_VELOCITY = 0x2051
HD_NOMINAL_MAX_FORCE = 0x2603
HD_CURRENT_FORCE = 0x2700
HD_FORCE_OUTPUT = 0x4000
HD_INVALID_HANDLE = 0xFFFFFFFF
HD_DEFAULT_DEVICE = None
HD_CALLBACK_DONE = 0
HD_CALLBACK_CONTINUE = 1
HD_DEFAULT_SCHEDULER_PRIORITY = 0xFFFF // 2
HD_DEVICE_BUTTON_1 = 1 << 0
HD_DEVICE_BUTTON_2 = 1 << 1

#: Names of the HD error codes we report by name.
HD_ERROR_NAMES = {
    0x0100: "HD_INVALID_ENUM", 0x0101: "HD_INVALID_VALUE", 0x0102: "HD_INVALID_OPERATION",
    0x0104: "HD_BAD_HANDLE", 0x0200: "HD_WARM_MOTORS", 0x0201: "HD_EXCEEDED_MAX_FORCE",
    0x0202: "HD_EXCEEDED_MAX_FORCE_IMPULSE", 0x0203: "HD_EXCEEDED_MAX_VELOCITY",
    0x0204: "HD_FORCE_ERROR", 0x0300: "HD_DEVICE_FAULT",
    0x0301: "HD_DEVICE_ALREADY_INITIATED", 0x0302: "HD_COMM_ERROR",
    0x0303: "HD_COMM_CONFIG_ERROR", 0x0304: "HD_TIMER_ERROR", 0x0400: "HD_ILLEGAL_BEGIN",
    0x0401: "HD_ILLEGAL_END", 0x0402: "HD_FRAME_ERROR", 0x0500: "HD_INVALID_PRIORITY",
    0x0501: "HD_SCHEDULER_FULL", 0x0600: "HD_INVALID_LICENSE",
}

#: Environment variable naming the HD library when no path is given.
HD_LIB_ENV = "LFH_HD_LIB"
#: Library name the loader searches for by default.
HD_LIB_DEFAULT = "libHD.so"


class _HDErrorInfo(ctypes.Structure):
    _fields_ = [("errorCode", ctypes.c_uint), ("internalErrorCode", ctypes.c_int),
                ("hHD", ctypes.c_uint)]


#: ``HDCallbackCode (HDCALLBACK *HDSchedulerCallback)(void *pUserData)`` (cdecl on Linux).
HDSchedulerCallback = ctypes.CFUNCTYPE(ctypes.c_uint, ctypes.c_void_p)


# ---------------------------------------------------------------- force clamp


def clamp_force(force_n: Sequence[float] | np.ndarray, max_force_n: float) -> np.ndarray:
    """Return the force limited to ``|F| <= max_force_n`` (direction kept); zero if not finite.

    Parameters
    ----------
    force_n
        (3,) force [N].
    max_force_n
        Largest force norm [N], >= 0.
    """
    f = np.asarray(force_n, dtype=float).reshape(-1)
    if f.shape != (3,) or not np.isfinite(f).all():
        return np.zeros(3)
    n = float(np.linalg.norm(f))
    if n > max_force_n:
        f = f * (max_force_n / n)
    return f


# ---------------------------------------------------------------- interface


@dataclass(frozen=True)
class StylusReading:
    """One reading of the stylus.

    Attributes
    ----------
    pos_mm
        (3,) position in the device frame [mm].
    buttons
        Button bit mask (``HD_DEVICE_BUTTON_1 = 1``, ``HD_DEVICE_BUTTON_2 = 2``).
    stamp_s
        ``time.monotonic()`` of the reading [s].
    """

    pos_mm: tuple[float, float, float]
    buttons: int = 0
    stamp_s: float = 0.0


class HapticDevice(abc.ABC):
    """A stylus that reads a position and may render a force (device frame, see module)."""

    #: whether :meth:`command_force` reaches the operator's hand
    renders_force: bool = True

    def __init__(self, max_force_n: float = 3.0, force_timeout_s: float = 0.05) -> None:
        self.max_force_n = _finite("max_force_n", max_force_n, 0.0)
        self.force_timeout_s = _finite("force_timeout_s", force_timeout_s, 0.0, lo_open=True)
        # (fx, fy, fz, monotonic time set): replaced whole, so readers see one consistent tuple
        self._force_cmd: tuple[float, float, float, float] = (0.0, 0.0, 0.0, -math.inf)

    def __enter__(self) -> HapticDevice:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @abc.abstractmethod
    def start(self) -> None:
        """Open the device and start its servo loop."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Render zero force, stop the servo loop and release the device (idempotent)."""

    @abc.abstractmethod
    def read(self) -> StylusReading:
        """Return the latest stylus reading; raise :class:`HapticDeviceError` on a device fault."""

    def command_force(self, force_n: Sequence[float] | np.ndarray) -> np.ndarray:
        """Set the force to render [N, device frame]; returns it after the clamp."""
        f = clamp_force(force_n, self.max_force_n)
        self._force_cmd = (float(f[0]), float(f[1]), float(f[2]), time.monotonic())
        return f

    def current_force(self, now_s: float | None = None) -> np.ndarray:
        """Return the force the servo loop renders now: the last command, or zero once stale."""
        fx, fy, fz, t = self._force_cmd
        now_s = time.monotonic() if now_s is None else now_s
        if now_s - t > self.force_timeout_s:
            return np.zeros(3)
        return np.array([fx, fy, fz])

    def stats(self) -> dict[str, float]:
        """Device-side rates and counters for the node's status (may be empty)."""
        return {}


# ---------------------------------------------------------------- OpenHaptics


def load_hd_library(path: str | os.PathLike[str] | None = None) -> ctypes.CDLL:
    """Load the HD library and declare the prototypes of the calls we make.

    Parameters
    ----------
    path
        Library file or name; default ``$LFH_HD_LIB`` or ``libHD.so``.

    Raises
    ------
    HdLibraryNotFound
        If the library cannot be loaded or lacks one of the HD calls.
    """
    name = str(path) if path is not None else os.environ.get(HD_LIB_ENV, HD_LIB_DEFAULT)
    try:
        lib = ctypes.CDLL(name)
    except OSError as exc:
        raise HdLibraryNotFound(name, str(exc)) from exc
    c_uint, c_int, c_double = ctypes.c_uint, ctypes.c_int, ctypes.c_double
    protos: dict[str, tuple[object, list[object]]] = {
        "hdInitDevice": (c_uint, [ctypes.c_char_p]),
        "hdDisableDevice": (None, [c_uint]),
        "hdMakeCurrentDevice": (None, [c_uint]),
        "hdEnable": (None, [c_uint]),
        "hdDisable": (None, [c_uint]),
        "hdStartScheduler": (None, []),
        "hdStopScheduler": (None, []),
        "hdScheduleAsynchronous": (ctypes.c_ulong, [HDSchedulerCallback, ctypes.c_void_p,
                                                    ctypes.c_ushort]),
        "hdUnschedule": (None, [ctypes.c_ulong]),
        "hdBeginFrame": (None, [c_uint]),
        "hdEndFrame": (None, [c_uint]),
        "hdGetDoublev": (None, [c_uint, ctypes.POINTER(c_double)]),
        "hdGetIntegerv": (None, [c_uint, ctypes.POINTER(c_int)]),
        "hdSetDoublev": (None, [c_uint, ctypes.POINTER(c_double)]),
        "hdGetError": (_HDErrorInfo, []),
    }
    for fn, (restype, argtypes) in protos.items():
        try:
            f = getattr(lib, fn)
        except AttributeError as exc:
            raise HdLibraryNotFound(name, f"it does not export {fn}") from exc
        f.restype = restype
        f.argtypes = argtypes
    if hasattr(lib, "hdGetErrorString"):
        lib.hdGetErrorString.restype = ctypes.c_char_p
        lib.hdGetErrorString.argtypes = [c_uint]
    return lib


class OpenHapticsDevice(HapticDevice):
    """A Touch (Phantom Omni) through the OpenHaptics HD API (see the module docstring).

    Parameters
    ----------
    lib_path
        The HD library (default ``$LFH_HD_LIB`` or ``libHD.so``).
    device_name
        Device configuration name; ``None`` = ``HD_DEFAULT_DEVICE``.
    max_force_n
        Force clamp [N] (a Touch renders about 3.3 N peak, 0.88 N continuous).
    force_timeout_s
        No :meth:`command_force` for this long -> zero force [s].
    start_timeout_s
        How long :meth:`start` waits for the first servo tick [s].
    """

    def __init__(self, lib_path: str | os.PathLike[str] | None = None,
                 device_name: str | None = None, max_force_n: float = 3.0,
                 force_timeout_s: float = 0.05, start_timeout_s: float = 2.0) -> None:
        super().__init__(max_force_n, force_timeout_s)
        self.lib_path = lib_path
        self.device_name = device_name
        self.start_timeout_s = _finite("start_timeout_s", start_timeout_s, 0.0, lo_open=True)
        self._lib: ctypes.CDLL | None = None
        self._hhd = HD_INVALID_HANDLE
        self._sched: int | None = None
        self._callback = HDSchedulerCallback(self._servo)  # kept alive while scheduled
        self._pos = (ctypes.c_double * 3)()
        self._btn = ctypes.c_int(0)
        self._out = (ctypes.c_double * 3)()
        self._reading = StylusReading((0.0, 0.0, 0.0), 0, 0.0)
        self._ticks = 0
        self._force_errors = 0
        self._fault: HdError | None = None
        self._first_tick = threading.Event()
        self._running = False
        self._lock = threading.Lock()
        self._rate_t = time.monotonic()
        self._rate_ticks = 0

    def __repr__(self) -> str:
        return f"OpenHapticsDevice(lib={self.lib_path!r}, device={self.device_name!r})"

    # -------------------------------------------------------------- HD helpers

    def _error(self, call: str) -> HdError | None:
        assert self._lib is not None
        info = self._lib.hdGetError()
        if info.errorCode == HD_SUCCESS:
            return None
        text = HD_ERROR_NAMES.get(info.errorCode, "")
        if hasattr(self._lib, "hdGetErrorString"):
            try:
                s = self._lib.hdGetErrorString(info.errorCode)
                text = s.decode(errors="replace") if s else text
            except Exception:  # noqa: BLE001 - the string is a nicety
                pass
        return HdError(call, info.errorCode, info.internalErrorCode, text)

    def _check(self, call: str) -> None:
        err = self._error(call)
        if err is not None:
            raise err

    # -------------------------------------------------------------- lifecycle

    def start(self) -> None:
        """Load the library, open the device, enable forces, start the servo loop.

        Raises
        ------
        HdLibraryNotFound
            If the library cannot be loaded.
        HdError
            If the device cannot be initialised or the scheduler fails.
        """
        with self._lock:
            if self._running:
                return
            self._lib = load_hd_library(self.lib_path)
            name = self.device_name.encode() if self.device_name else HD_DEFAULT_DEVICE
            self._hhd = int(self._lib.hdInitDevice(name))
            err = self._error("hdInitDevice")
            if err is not None or self._hhd == HD_INVALID_HANDLE:
                self._hhd = HD_INVALID_HANDLE
                raise err or HdError("hdInitDevice", 0, 0, "returned HD_INVALID_HANDLE")
            try:
                self._lib.hdEnable(HD_FORCE_OUTPUT)
                self._check("hdEnable(HD_FORCE_OUTPUT)")
                self._fault = None
                self._first_tick.clear()
                self._sched = int(self._lib.hdScheduleAsynchronous(
                    self._callback, None, HD_DEFAULT_SCHEDULER_PRIORITY))
                self._check("hdScheduleAsynchronous")
                self._lib.hdStartScheduler()
                self._check("hdStartScheduler")
            except BaseException:
                self._release()
                raise
            self._running = True
        if not self._first_tick.wait(self.start_timeout_s):
            self.stop()
            raise HdError("hdStartScheduler", 0, 0,
                          f"(no servo tick within {self.start_timeout_s:.1f} s)")
        log.info("haptic device started (%s)", self.lib_path or HD_LIB_DEFAULT)

    def _release(self) -> None:
        lib = self._lib
        if lib is None:
            return
        try:
            lib.hdStopScheduler()
            if self._sched is not None:
                lib.hdUnschedule(self._sched)
            if self._hhd != HD_INVALID_HANDLE:
                lib.hdDisableDevice(self._hhd)
        finally:
            self._sched = None
            self._hhd = HD_INVALID_HANDLE

    def stop(self) -> None:
        """Render zero for a few servo ticks, then stop the scheduler and disable the device."""
        with self._lock:
            if not self._running:
                return
            self._force_cmd = (0.0, 0.0, 0.0, -math.inf)
            ticks = self._ticks
            deadline = time.monotonic() + 0.05
            while self._ticks < ticks + 3 and self._fault is None and time.monotonic() < deadline:
                time.sleep(0.001)
            self._running = False
            self._release()

    # -------------------------------------------------------------- servo loop

    def _servo(self, _user_data: int | None) -> int:
        """One scheduler tick (HD scheduler thread): read the stylus, write the force."""
        lib, h = self._lib, self._hhd
        try:
            lib.hdBeginFrame(h)
            lib.hdGetDoublev(HD_CURRENT_POSITION, self._pos)
            lib.hdGetIntegerv(HD_CURRENT_BUTTONS, ctypes.byref(self._btn))
            now = time.monotonic()
            f = self.current_force(now)
            self._out[0], self._out[1], self._out[2] = f[0], f[1], f[2]
            lib.hdSetDoublev(HD_CURRENT_FORCE, self._out)
            lib.hdEndFrame(h)
            err = self._error("servo frame")
            if err is not None:
                if 0x0200 <= err.code < 0x0300:    # force errors: recoverable
                    self._force_errors += 1
                else:
                    self._fault = err
                    self._first_tick.set()
                    return HD_CALLBACK_DONE
            self._reading = StylusReading((self._pos[0], self._pos[1], self._pos[2]),
                                          int(self._btn.value), now)
            self._ticks += 1
            self._first_tick.set()
            return HD_CALLBACK_CONTINUE
        except BaseException as exc:  # noqa: BLE001 - never raise into the C scheduler
            self._fault = HdError("servo callback", 0, 0, f"({type(exc).__name__}: {exc})")
            self._first_tick.set()
            return HD_CALLBACK_DONE

    # -------------------------------------------------------------- interface

    def read(self) -> StylusReading:
        """Return the latest servo-loop reading.

        Raises
        ------
        HdError
            If the servo loop stopped on a device error.
        """
        if self._fault is not None:
            raise self._fault
        return self._reading

    @property
    def ticks(self) -> int:
        """Servo callbacks run so far."""
        return self._ticks

    def stats(self) -> dict[str, float]:
        """``servo_hz`` since the previous call and ``force_errors``."""
        now = time.monotonic()
        dt = now - self._rate_t
        rate = (self._ticks - self._rate_ticks) / dt if dt > 0 else 0.0
        self._rate_t, self._rate_ticks = now, self._ticks
        return {"servo_hz": rate, "force_errors": float(self._force_errors)}
