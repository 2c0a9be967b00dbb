r"""Replay the edited force of ``lfh annotate`` through the haptic device, over the bus.

:class:`ForceReplay` is the bus's :class:`lfh_casadi.editor.sink.ForceSink`:
``lfh annotate --replay ENDPOINT`` builds one and hands it to the editor's
view, so the editor itself never imports the bus. It owns one Zenoh session
(:func:`bridge.config.open_session`) and one publisher on the robot's force
key (``lfh/<robot>/force``, :attr:`bridge.keys.Keys.force`).
:meth:`ForceReplay.start` takes the sample times ``t`` [s] and the forces to
render from the cursor on, and a thread publishes one
:class:`bridge.messages.Force` per sample at the recorded spacing (sample
``j`` at ``(t[j] - t[0]) / speed`` after the start), so the device driver
(``lfh run touch``, ...) renders the edited force as it was felt during the
flight, scaled. When the last sample is out, or on :meth:`ForceReplay.stop`,
one zero force follows, so the device does not hold the last one.

Given the editor's scale ``rho_hat`` and the recorded ``F0`` too (the editor
passes both), each force is followed by a :class:`bridge.messages.Replay`
on ``lfh/<robot>/replay`` (:attr:`bridge.keys.Keys.replay`) with the same
stamp: the sample time, ``rho_hat``, ``F0`` and the played force, which
``lfh run foxglove`` plots and ``lfh record`` records. Nothing is published
there without them.

Wire format: the bus's ``geometry_msgs/msg/WrenchStamped`` CDR bytes
(:func:`bridge.messages.encode`); ``force_n`` the edited force ``rho_hat F0``
[N] (a 2-D session's padded with z = 0), zero torque, ``stamp_ns`` the
recorded sample time ``round(t[j] * 1e9)`` (the session's clock, so a
listener can tell which sample a force belongs to), ``frame_id`` the
device's expected frame (``world``). Nothing else may publish on the key
meanwhile: run the device driver without the haptic loop. The publisher is
express with congestion control *block*: on a loaded machine a slow link
delays the replay's thread instead of dropping forces.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from typing import Any

import numpy as np

from bridge import messages as M
from bridge.config import BusSettings, open_session
from bridge.keys import Keys
from lfh_casadi.errors import ValidationError

log = logging.getLogger(__name__)

#: samples published per wake-up at most when the thread is behind
MAX_BURST = 50


class ForceReplay:
    """Publishes a force trajectory on ``lfh/<robot>/force`` at its recorded timing.

    Use as a context manager (or :meth:`open` / :meth:`close`).

    Parameters
    ----------
    keys
        The robot's keys (``Keys(robot)``).
    bus
        Bus settings, e.g. ``BusSettings(connect=["tcp/127.0.0.1:7448"])``.
    frame_id
        Frame of the published forces (the device driver drops other frames).
    speed
        Replay speed (1: the recorded timing).
    """

    def __init__(self, keys: Keys, bus: BusSettings | None = None, frame_id: str = "world",
                 speed: float = 1.0) -> None:
        if not (np.isfinite(speed) and speed > 0):
            raise ValidationError("speed", f"expected a finite number > 0, got {speed!r}")
        self.keys = keys
        self.bus = bus if bus is not None else BusSettings()
        self.frame_id = frame_id
        self.speed = float(speed)
        #: forces published since :meth:`open` (zero forces at the end included)
        self.published = 0
        #: Replay messages published since :meth:`open`
        self.published_replay = 0
        self._stack: contextlib.ExitStack | None = None
        #: the Zenoh session (``None`` when closed)
        self.session: Any = None
        self._pub: Any = None
        self._pub_replay: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()

    @property
    def key(self) -> str:
        """The force key published on."""
        return self.keys.force.key

    @property
    def target(self) -> str:
        """Where the force goes, for the editor's status line: the force key."""
        return self.key

    # ---------------------------------------------------------- lifecycle

    def open(self) -> ForceReplay:
        """Open the Zenoh session and declare the force publisher."""
        if self._stack is None:
            stack = contextlib.ExitStack()
            self.session = stack.enter_context(open_session(self.bus))
            # block, not drop, when the link is congested: the replay thread only
            # publishes (a starved process would otherwise lose forces under load)
            import zenoh

            self._pub = self.session.declare_publisher(
                self.key, express=True, congestion_control=zenoh.CongestionControl.BLOCK)
            self._pub_replay = self.session.declare_publisher(
                self.keys.replay.key, congestion_control=zenoh.CongestionControl.BLOCK)
            self._stack = stack
        return self

    def close(self) -> None:
        """Stop a running replay (zero force) and close the session."""
        self.stop()
        if self._stack is not None:
            stack, self._stack = self._stack, None
            with self._lock:
                self._pub = self._pub_replay = None
            self.session = None
            stack.close()

    def __enter__(self) -> ForceReplay:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------- replay

    @property
    def running(self) -> bool:
        """A replay is being published."""
        return self._thread is not None and self._thread.is_alive()

    def start(self, t: np.ndarray, force_n: np.ndarray, *, rho_hat: np.ndarray | None = None,
              force0_n: np.ndarray | None = None) -> None:
        """Publish ``force_n[j]`` at ``(t[j] - t[0]) / speed`` from now (a running replay stops).

        The arguments are those of :meth:`lfh_casadi.editor.sink.ForceSink.start`; with
        ``rho_hat`` and ``force0_n`` a :class:`~bridge.messages.Replay` follows each force.
        """
        if self._pub is None:
            raise ValidationError("replay", "the bus session is not open; use ForceReplay as a "
                                            "context manager or call open()")
        t = np.asarray(t, dtype=float).reshape(-1)
        f = np.asarray(force_n, dtype=float)
        if f.ndim != 2 or f.shape[0] != t.size or f.shape[1] not in (2, 3):
            raise ValidationError("force_n", f"expected a ({t.size}, 2 or 3) array, got {f.shape}")
        if t.size == 0 or np.any(np.diff(t) < 0) or not np.all(np.isfinite(t)):
            raise ValidationError("t", "expected finite, increasing sample times (K >= 1)")
        f = _padded(f)
        extra = None
        if (rho_hat is None) != (force0_n is None):
            raise ValidationError("rho_hat", "expected rho_hat and force0_n together, or neither")
        if rho_hat is not None:
            rho = np.asarray(rho_hat, dtype=float).reshape(-1)
            f0 = np.asarray(force0_n, dtype=float)
            if rho.shape != t.shape or not np.all(np.isfinite(rho)):
                raise ValidationError("rho_hat", f"expected {t.size} finite scales, "
                                                 f"got shape {rho.shape}")
            if f0.shape != np.asarray(force_n).shape or not np.all(np.isfinite(f0)):
                raise ValidationError("force0_n", f"expected finite forces of shape "
                                                  f"{np.asarray(force_n).shape}, got {f0.shape}")
            extra = (rho.copy(), _padded(f0))
        self.stop()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, args=(t, f.copy(), extra),
                                        name="lfh-annotate-replay", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop a running replay; it ends with a zero force."""
        self._stop.set()
        th, self._thread = self._thread, None
        if th is not None:
            th.join(timeout=2.0)

    def _put(self, force_n: np.ndarray, stamp_ns: int, replay: M.Replay | None = None) -> None:
        with self._lock:
            if self._pub is not None:
                self._pub.put(M.encode(M.Force(force_n, stamp_ns=stamp_ns, frame_id=self.frame_id)))
                self.published += 1
                if replay is not None:
                    self._pub_replay.put(M.encode(replay))
                    self.published_replay += 1

    def _run(self, t: np.ndarray, f: np.ndarray,
             extra: tuple[np.ndarray, np.ndarray] | None) -> None:
        start = time.perf_counter()
        due = (t - t[0]) / self.speed
        stamps = np.round(t * 1e9).astype(np.int64)
        j, n = 0, t.size
        try:
            while j < n and not self._stop.is_set():
                wait = due[j] - (time.perf_counter() - start)
                if wait > 0 and self._stop.wait(wait):
                    break
                # every sample due by now, in bursts of MAX_BURST when behind (none dropped)
                k = int(np.searchsorted(due, time.perf_counter() - start, side="right"))
                k = min(max(k, j + 1), j + MAX_BURST)
                for i in range(j, k):
                    replay = None if extra is None else M.Replay(
                        float(t[i]), float(extra[0][i]), extra[1][i], f[i], int(stamps[i]),
                        self.frame_id)
                    self._put(f[i], int(stamps[i]), replay)
                j = k
            self._put(np.zeros(3), int(stamps[max(j, 1) - 1]))
        except Exception:  # the session closed under us: nothing left to stop
            log.exception("force replay stopped by an error")
        log.debug("replay: %d of %d samples published", min(j, n), n)


def _padded(f: np.ndarray) -> np.ndarray:
    """(K, 3) forces: a 2-D session's padded with z = 0."""
    return np.column_stack([f, np.zeros(f.shape[0])]) if f.shape[1] == 2 else f
