"""A keyboard as a haptic device, for people without a stylus (no force).

Wire format
-----------
Single key presses on a terminal, read raw (``termios`` non-canonical mode,
no echo) from a file descriptor, stdin by default; a pipe works too (no
terminal mode is set then), which is how the tests drive it. No GUI or other
dependency.

Address form
------------
A file descriptor (``fd=0``, the terminal ``lfh run keyboard`` runs in).

Keys move a **virtual stylus** in the OpenHaptics device frame (x right,
y up, z towards the operator, mm), so the node's usual mapping
(:func:`lfh_casadi.loop.stylus.stylus_to_velocity`) turns it into ``x_vd``:

=====  =====================================  =========================
key    virtual stylus                         x_vd with the default map
=====  =====================================  =========================
w / s  z -= step / z += step                  forward / back
a / d  x -= step / x += step                  left / right
r / f  y += step / y -= step                  up / down
space  back to neutral                        stop
q      device closes (fault: the node stops commanding)
=====  =====================================  =========================

Each press moves the stylus by ``step_mm`` (the command holds until the next
key), clamped to ``±range_mm`` per axis. Forces are accepted and clamped
like on a real device but not rendered (:attr:`KeyboardDevice.renders_force`
is false); the last one is kept in :attr:`KeyboardDevice.last_force_n`.
"""

from __future__ import annotations

import logging
import os
import select
import threading
import time
from collections.abc import Sequence

import numpy as np

from drivers.devices.haptic import HapticDevice, StylusReading
from drivers.errors import HapticDeviceError

log = logging.getLogger(__name__)

#: key -> (axis, sign) of the virtual stylus step
KEY_STEPS: dict[str, tuple[int, float]] = {
    "w": (2, -1.0), "s": (2, 1.0), "a": (0, -1.0), "d": (0, 1.0), "r": (1, 1.0), "f": (1, -1.0),
}


class KeyboardClosed(HapticDeviceError):
    """The keyboard stream ended or the operator pressed ``q``."""


class KeyboardDevice(HapticDevice):
    """A virtual stylus driven by key presses (see the module docstring).

    Parameters
    ----------
    fd
        File descriptor to read (default 0, stdin); not closed by :meth:`stop`.
    step_mm
        Stylus step per key press [mm].
    range_mm
        Per-axis limit of the virtual stylus [mm].
    neutral_mm
        Where space puts the stylus (match the mapping's neutral point).
    """

    renders_force = False

    def __init__(self, fd: int = 0, step_mm: float = 10.0, range_mm: float = 80.0,
                 neutral_mm: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        super().__init__(max_force_n=3.0, force_timeout_s=0.05)
        self.fd = int(fd)
        self.step_mm = float(step_mm)
        self.range_mm = float(range_mm)
        self.neutral_mm = np.asarray(neutral_mm, dtype=float).reshape(3)
        self._pos = self.neutral_mm.copy()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed: str | None = None
        self._saved_tty: list | None = None
        self.keys_read = 0
        self.last_force_n = np.zeros(3)

    def start(self) -> None:
        """Put the terminal in raw mode (if it is one) and start the reader thread."""
        if self._thread is not None:
            return
        if os.isatty(self.fd):
            import termios
            import tty

            self._saved_tty = termios.tcgetattr(self.fd)
            tty.setcbreak(self.fd)   # keys one by one, no echo; Ctrl-C still works
            print("keyboard: w/s fwd/back, a/d left/right, r/f up/down, space stop, q quit",
                  flush=True)
        self._stop.clear()
        self._closed = None
        self._thread = threading.Thread(target=self._reader, name="lfh-keyboard", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the reader thread and restore the terminal."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
            self._thread = None
        if self._saved_tty is not None:
            import termios

            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved_tty)
            self._saved_tty = None

    def _reader(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.fd], [], [], 0.05)
                if not ready:
                    continue
                data = os.read(self.fd, 64)
            except OSError as exc:
                self._closed = f"keyboard read failed: {exc}"
                return
            if not data:
                self._closed = "keyboard input ended"
                return
            for ch in data.decode(errors="ignore"):
                if not self.press(ch):
                    return

    def press(self, key: str) -> bool:
        """Apply one key; ``False`` once the device closed (``q``)."""
        key = key.lower()
        with self._lock:
            self.keys_read += 1
            if key == "q":
                self._closed = "operator pressed q"
                return False
            if key == " ":
                self._pos = self.neutral_mm.copy()
            elif key in KEY_STEPS:
                axis, sign = KEY_STEPS[key]
                p = self._pos[axis] + sign * self.step_mm
                centre = self.neutral_mm[axis]
                lo, hi = centre - self.range_mm, centre + self.range_mm
                self._pos[axis] = min(max(p, lo), hi)
        return True

    def read(self) -> StylusReading:
        """Return the virtual stylus; raise :class:`KeyboardClosed` once input ended or ``q``."""
        if self._closed is not None:
            raise KeyboardClosed(self._closed)
        with self._lock:
            p = self._pos
            return StylusReading((float(p[0]), float(p[1]), float(p[2])), 0, time.monotonic())

    def command_force(self, force_n: Sequence[float] | np.ndarray) -> np.ndarray:
        """Clamp and keep the force (a keyboard cannot render it)."""
        f = super().command_force(force_n)
        self.last_force_n = f
        return f
