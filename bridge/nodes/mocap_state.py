"""Drone state from its motion-capture pose (``lfh run mocap-state``).

Wire format
-----------
Subscribes ``lfh/<robot>/pose/<body>`` (``Pose``, the drone's rigid body, as
``lfh run natnet`` publishes it) and publishes ``lfh/<robot>/state``
(``State`` / ``nav_msgs/Odometry``) once per pose, at the mocap rate, and
``lfh/<robot>/status/mocap-state``.

Estimate
--------
Position and velocity come from the Kalman filter of
:mod:`lfh_casadi.estimation.mocap` (constant-acceleration model by default;
why that filter, and its defaults, are explained there). The pose's
``stamp_ns`` is its capture time: the filter takes it as the sample time,
and the published state is carried from it to the moment of publishing
(latency compensation), which is the state's ``stamp_ns``. Stamps must be
this machine's wall clock (``time.time_ns()``), as the mocap node's are.
The orientation is the pose's; the body angular velocity comes from the
quaternion stream (:class:`lfh_casadi.estimation.attitude.AngularRateEstimator`:
the relative rotation between consecutive accepted poses over their stamps'
interval, low-passed with ``ang_vel_tau_s``), restarted with every new track.

Failsafes
---------
* **outlier** (a marker swap, a reflection): rejected by the filter's gate,
  counted (``pose/outlier``); the state is the track's prediction.
* **tracking loss** (no accepted pose *arrives* for ``max_gap_s``, a gap of
  more than ``max_gap_s`` between the *stamps* of two poses, or
  ``max_rejects`` outliers in a row): counted (``tracking/lost``), a status
  with watchdog TRIPPED goes out at once, and **no state is published**, so
  consumers (the haptic loop's ``stale_s``) see it go stale; never a jump.
* **late poses** (a loaded machine, a backlog on the network): the silence
  is reported as above, but poses that then arrive with stamps that continue
  the track (no gap in the capture) are the same track: states resume at
  once from them (``tracking/recovered``), with no new warm-up.
* **recovery** after a gap in the stamps or a run of outliers: a new track
  starts at the new pose and is published only after ``warmup_poses``
  poses spanning ``warmup_s`` (``tracking/recovered``), so no velocity of
  the old track leaks into it.
* a pose stamped at or before the previous one is dropped
  (``pose/out_of_order``); a pose in another frame is dropped
  (``dropped/pose/frame``).
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field, fields
from typing import Any

from bridge import messages as M
from bridge.config import BusSettings
from bridge.keys import Keys, _check_name
from bridge.nodes.base import Node, RateMeter
from lfh_casadi.errors import ValidationError
from lfh_casadi.estimation.attitude import AngularRateEstimator, AngularRateSettings
from lfh_casadi.estimation.mocap import MocapFilter, MocapFilterSettings, Update


@dataclass(frozen=True)
class MocapStateSettings:
    """Settings of the mocap-state node (the ``[mocap-state]`` table of a rig file).

    The filter's settings (:class:`~lfh_casadi.estimation.mocap.MocapFilterSettings`:
    ``pos_noise_m``, ``model``, ``jerk_psd_m2_s5``, ``accel_psd_m2_s3``,
    ``gate_sigma``, ``gate_min_m``, ``max_rejects``, ``max_gap_s``,
    ``max_predict_s``, ``warmup_poses``, ``warmup_s``) sit in the same table.
    """

    #: the drone's rigid body (``pose/<body>``)
    body: str = "drone"
    #: rate the mocap streams at [Hz]; ``lfh up --check`` compares the timeouts with it
    mocap_rate_hz: float = 120.0
    #: world frame of the poses and the state
    frame_id: str = "world"
    #: body frame of the state
    child_frame_id: str = "base_link"
    #: the filter
    filter: MocapFilterSettings = field(default_factory=MocapFilterSettings)
    #: low-pass time constant of the angular velocity [s]
    ang_vel_tau_s: float = 0.02
    #: orientation changes faster than this are tracking glitches, skipped [rad/s]
    max_ang_vel_rad_s: float = 35.0

    def __post_init__(self) -> None:
        _check_name("body", self.body)
        if not (isinstance(self.mocap_rate_hz, (int, float)) and not isinstance(
                self.mocap_rate_hz, bool) and 1.0 <= self.mocap_rate_hz <= 2000.0):
            raise ValidationError("mocap_rate_hz", f"expected a rate in [1, 2000] Hz, got "
                                                   f"{self.mocap_rate_hz!r}")
        if not isinstance(self.filter, MocapFilterSettings):
            raise ValidationError("filter", "expected MocapFilterSettings")
        self.rate_settings  # noqa: B018 - validates ang_vel_tau_s, max_ang_vel_rad_s

    @property
    def rate_settings(self) -> AngularRateSettings:
        """The angular velocity estimator's settings (its gap limit is the filter's)."""
        try:
            return AngularRateSettings(self.ang_vel_tau_s, self.filter.max_gap_s,
                                       self.max_ang_vel_rad_s)
        except ValidationError as exc:
            name = {"tau_s": "ang_vel_tau_s", "max_rate_rad_s": "max_ang_vel_rad_s"}.get(
                exc.field, exc.field)
            raise ValidationError(name, str(exc).split(": ", 1)[-1]) from None

    @classmethod
    def from_mapping(cls, table: dict[str, Any]) -> MocapStateSettings:
        """Read the settings from a TOML table; unknown keys raise naming them."""
        own = {f.name for f in fields(cls)} - {"filter"}
        flt = {f.name for f in fields(MocapFilterSettings)}
        unknown = sorted(set(table) - own - flt)
        if unknown:
            raise ValidationError(f"mocap-state.{unknown[0]}", f"unknown setting; expected one "
                                                               f"of {sorted(own | flt)}")
        try:
            filt = MocapFilterSettings(**{k: v for k, v in table.items() if k in flt})
            return cls(**{k: v for k, v in table.items() if k in own}, filter=filt)
        except ValidationError as exc:
            raise ValidationError(f"mocap-state.{exc.field}",
                                  str(exc).split(": ", 1)[-1]) from None


class MocapStateNode(Node):
    """``pose/<body>`` -> ``state`` through the mocap filter (see the module docstring).

    Parameters
    ----------
    keys
        The robot's keys.
    settings
        Body, frames and filter settings.
    bus
        Bus session settings.
    name
        Node name (``status/<name>``).
    """

    def __init__(self, keys: Keys, settings: MocapStateSettings = MocapStateSettings(),
                 bus: BusSettings | None = None, name: str = "mocap-state") -> None:
        super().__init__(name, keys, bus, period_s=0.005)
        self.settings = settings
        self.filter = MocapFilter(settings.filter)
        self.rate = AngularRateEstimator(settings.rate_settings)
        self._lock = threading.Lock()
        self.rates = {"pose": RateMeter(), "state": RateMeter()}
        self.published = 0
        #: seconds from a pose's arrival to its state being handed to Zenoh (last 4096)
        self.latencies_s: deque[float] = deque(maxlen=4096)
        self._lost_once = False
        self._was_ready = False
        self._last_predicted_s = 0.0
        #: time.monotonic() of the last accepted pose's arrival
        self._accepted_rx = -math.inf
        #: no accepted pose has arrived for max_gap_s: no state until one does
        self._silent = False

    def _declare(self, session: Any) -> None:
        self._pub = session.declare_publisher(self.keys.state.key, express=True)
        self.subscribe(self.keys.pose(self.settings.body).key, self._on_pose, "pose")

    def _on_pose(self, sample: Any) -> None:
        t0 = time.perf_counter()
        msg = self.decode_in_frame(sample, self.settings.frame_id, "pose")
        if msg is None:
            return
        self.rates["pose"].tick()
        lost = ""
        with self._lock:
            result = self.filter.update(msg.pos_m, msg.stamp_ns)
            if result in (Update.STARTED, Update.RESTARTED, Update.LOST):
                self.rate.reset()
            if result in (Update.STARTED, Update.RESTARTED, Update.ACCEPTED):
                self.rate.update(msg.quat_xyzw, msg.stamp_ns)
                self._accepted_rx = time.monotonic()
                if result is Update.RESTARTED and not self._silent:
                    lost = (f"a gap of more than {self.settings.filter.max_gap_s:g} s in the "
                            f"stamps of {self.settings.body!r}")
                self._silent = False
            ang_vel = self.rate.rate_rad_s
            now_ns = time.time_ns()
            est = None if self._silent else self.filter.estimate(now_ns)
        if result is Update.OUTLIER:
            self.counters.add("pose/outlier")
        elif result is Update.OUT_OF_ORDER:
            self.counters.add("pose/out_of_order")
        elif result is Update.LOST:
            self._lose("tracking lost: a run of outlier poses")
        if lost:
            self._lose(lost)
        if est is None:
            return
        if not self._was_ready:
            self._was_ready = True
            if self._lost_once:
                self.counters.add("tracking/recovered")
        self._pub.put(M.encode(M.State(est.pos_m, est.vel_m_s, msg.quat_xyzw, ang_vel,
                                       stamp_ns=now_ns, frame_id=self.settings.frame_id,
                                       child_frame_id=self.settings.child_frame_id)))
        self._last_predicted_s = est.predicted_s
        self.published += 1
        self.rates["state"].tick()
        self.latencies_s.append(time.perf_counter() - t0)

    def _lose(self, why: str) -> None:
        self._lost_once = True
        self._was_ready = False
        self.fault("tracking/lost", why)
        self.publish_status()  # the fault is seen now, not at the next status period

    def _periodic(self, now: float) -> None:
        # the watchdog counts from the arrival of the last accepted pose, not from its
        # stamp: a pose delivered late (a loaded machine, a backlog) is still a pose of the
        # track; the filter itself restarts the track when the stamps show a gap
        with self._lock:
            silent = (self.filter.tracking and not self._silent
                      and now - self._accepted_rx > self.settings.filter.max_gap_s)
            if silent:
                self._silent = True
        if silent:
            self._lose(f"no pose of {self.settings.body!r} for "
                       f"{self.settings.filter.max_gap_s:g} s")

    def health(self) -> tuple[dict[str, float], int, str]:
        """Pose and state rates; TRIPPED while no converged track is published."""
        rates = {f"{k}_hz": r.rate() for k, r in self.rates.items()}
        body = self.settings.body
        with self._lock:
            ready, tracking, silent = self.filter.ready, self.filter.tracking, self._silent
        if not tracking or silent:
            what = "tracking lost" if self._lost_once else "no pose yet"
            return rates, M.WATCHDOG_TRIPPED, f"{what} of {body!r}: no state published"
        if not ready:
            return rates, M.WATCHDOG_TRIPPED, f"{body!r}: new track warming up, no state yet"
        return rates, M.WATCHDOG_OK, (f"tracking {body!r}, latency compensated "
                                      f"{1e3 * self._last_predicted_s:.1f} ms")


def settings_replace(settings: MocapStateSettings, **filter_changes: Any) -> MocapStateSettings:
    """Return ``settings`` with some filter settings changed (for tests and benches)."""
    return dataclasses.replace(settings, filter=dataclasses.replace(settings.filter,
                                                                    **filter_changes))
