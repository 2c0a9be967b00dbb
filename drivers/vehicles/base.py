"""The vehicle interface: what the generic vehicle node needs from a drone.

A :class:`Vehicle` is one connection to one drone (or simulator) in the
**bus world frame** (ENU-like: x east/forward, y north/left, z up; metres,
seconds, radians). Each backend maps it to its own protocol and frames:

* :class:`~drivers.vehicles.mock.MockVehicle` (:mod:`drivers.vehicles.mock`):
  integrates the commanded velocity; tests and demos;
* ``TelloVehicle`` (:mod:`drivers.vehicles.tello_node`): the Tello SDK over UDP;
* ``MavlinkVehicle`` (:mod:`drivers.vehicles.mavlink_node`): PX4 and ArduPilot;
* ``AirSimVehicle`` (:mod:`drivers.vehicles.airsim_node`): AirSim's msgpack-rpc;
* ``SimVehicle`` (:mod:`drivers.sim.vehicle`): any
  :class:`~drivers.sim.base.DroneSim` (the analytic and the MuJoCo simulator).

The generic node (:class:`drivers.vehicles.node.VehicleNode`) calls, in order:

1. :meth:`Vehicle.listen` (once, before anything else), then
   :meth:`Vehicle.connect` (open the link, wait for the vehicle, take off or
   arm if the backend's settings say so; raises the backend's startup
   errors);
2. on the node's thread, every period: :meth:`Vehicle.service` (housekeeping
   of backends without a thread of their own: reconnects, state polls), then,
   if it says the link is up, :meth:`Vehicle.send_velocity` with a fresh
   command or :meth:`Vehicle.hold` without one; and
   :meth:`Vehicle.link_problem` for the watchdog;
3. on exit: :meth:`Vehicle.hold`, :meth:`Vehicle.land` (bounded, when asked
   or when :attr:`Vehicle.flying`), :meth:`Vehicle.close`.

States reach the node through the callback given to :meth:`Vehicle.listen`,
called from whatever thread receives them (a backend's receive thread, or
the node's thread inside :meth:`Vehicle.service`); :meth:`Vehicle.read_state`
returns the newest one.
"""

from __future__ import annotations

import abc
import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

StateListener = Callable[["VehicleState"], None]
"""Called with every new :class:`VehicleState` (keep it short; it must not raise)."""


@dataclass(frozen=True, eq=False)   # array fields: identity equality
class VehicleState:
    """What a vehicle last reported, in the bus world frame.

    Attributes
    ----------
    pos_m
        (3,) position [m].
    vel_m_s
        (3,) velocity [m/s].
    quat_xyzw
        (4,) body (FLU) attitude in the world, ``x, y, z, w``.
    ang_vel_rad_s
        (3,) body angular velocity [rad/s].
    t_monotonic
        When it was received (``time.monotonic``).
    battery_pct
        Battery level [%], ``nan`` when the vehicle does not report it.
    """

    pos_m: np.ndarray
    vel_m_s: np.ndarray
    quat_xyzw: np.ndarray
    ang_vel_rad_s: np.ndarray
    t_monotonic: float
    battery_pct: float = math.nan


@dataclass(frozen=True)
class VehicleTexts:
    """How a backend names its commands in counters, rates and status messages.

    The node's counters are ``watchdog/<hold_word>`` (a hold began) and
    ``send_fault`` (a command could not be sent); its rates ``cmd_vel_hz``,
    ``<command_rate>_hz`` and ``state_hz``.
    """

    #: the zero-velocity command: "hold" or "hover" (log: "<word>ing")
    hold_word: str = "hold"
    #: the status text while holding, after "no cmd_vel: "
    hold_text: str = "holding (zero velocity)"
    #: the rate name of the commands sent to the vehicle
    command_rate: str = "commands"
    #: the counter of a failed send
    send_fault: str = "fault/send"


class Vehicle(abc.ABC):
    """One drone behind a small interface (see the module docstring).

    Subclasses call ``super().__init__()``, set :attr:`name` and :attr:`texts`,
    implement the abstract methods and hand every new state to :meth:`_emit`;
    the other methods have defaults.
    """

    #: the backend's name: the node's status is ``status/<name>``, link counters ``<name>/<k>``
    name: str = "vehicle"
    #: counter, rate and status names (see :class:`VehicleTexts`)
    texts: VehicleTexts = VehicleTexts()

    def __init__(self) -> None:
        self._listener: StateListener | None = None
        self._latest: VehicleState | None = None
        self._latest_lock = threading.Lock()

    # ------------------------------------------------------------ lifecycle

    def listen(self, on_state: StateListener | None) -> None:
        """Have ``on_state`` called with every new state (``None``: stop)."""
        self._listener = on_state

    def _emit(self, state: VehicleState) -> None:
        """Keep a new state as :meth:`read_state` and hand it to the listener (for subclasses)."""
        with self._latest_lock:
            self._latest = state
        listener = self._listener
        if listener is not None:
            listener(state)

    @abc.abstractmethod
    def connect(self) -> None:
        """Open the link and bring the vehicle up (take off / arm if configured).

        Raises
        ------
        DriverError, OSError, ValidationError
            The backend's startup errors (the node's command line exits with 2).
        """

    @abc.abstractmethod
    def close(self) -> None:
        """Close the link (bounded; idempotent)."""

    # ------------------------------------------------------------ commands

    @abc.abstractmethod
    def send_velocity(self, vel_world_m_s: np.ndarray, yaw_rate_rad_s: float,
                      stamp_ns: int) -> None:
        """Command a world-frame velocity [m/s] and yaw rate about world z [rad/s].

        Parameters
        ----------
        vel_world_m_s
            (3,) finite velocity in the bus world frame [m/s].
        yaw_rate_rad_s
            Yaw rate about world z (counter-clockwise seen from above) [rad/s].
        stamp_ns
            The command's stamp (``VelocityCommand.stamp_ns``).

        Raises
        ------
        DriverError, OSError
            If the command could not be sent (the node counts it as
            ``texts.send_fault``).
        """

    @abc.abstractmethod
    def hold(self) -> None:
        """Command zero velocity (hover in place); raises like :meth:`send_velocity`."""

    @abc.abstractmethod
    def land(self) -> bool:
        """Land, waiting a bounded time; never raises. Whether the vehicle confirmed it."""

    @property
    def flying(self) -> bool:
        """Whether this connection took the vehicle off (the node then lands it on exit)."""
        return False

    # ------------------------------------------------------------ state and health

    def read_state(self) -> VehicleState | None:
        """Return the newest state, or ``None`` before any arrived."""
        with self._latest_lock:
            return self._latest

    @abc.abstractmethod
    def link_problem(self, now: float) -> str | None:
        """Why the link is down (the node's TRIPPED status message), or ``None`` if it is up.

        Parameters
        ----------
        now
            ``time.monotonic()`` of the check.
        """

    def service(self, now: float) -> bool:
        """Housekeeping on the node's thread, every period; whether commands can go out now.

        The default does nothing and returns ``True``. A backend without a
        thread of its own reconnects and polls its state here, and returns
        ``False`` while it has no link (the node then sends nothing).

        Raises
        ------
        DriverError, OSError
            Counted by the node as ``texts.send_fault``.
        """
        return True

    def counts(self) -> Mapping[str, int]:
        """Return the link's own counters (the status shows them as ``<name>/<key>``)."""
        return {}

    def describe(self) -> str:
        """Return a short state for the status message (e.g. the flight mode), or ``""``."""
        return ""
