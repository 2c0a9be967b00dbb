"""The haptic device as a bus node (``lfh run touch``, ``lfh run keyboard``).

Two loops (``--loop``):

* ``servo`` (the default): the haptic loop closes in this process, in C.
  The servo (:class:`lfh_casadi.loop.servo.Servo`, its law from the
  ``[haptic]`` table of ``--rig``, its stylus mapping from the mapping
  flags) runs in the device's own thread: for ``touch`` the OpenHaptics
  scheduler calls it (:class:`drivers.devices.servo_device.ServoHapticsDevice`),
  for ``keyboard`` a C timer thread at ``--rate``
  (:class:`drivers.devices.servo_device.TimedServo`, fed the keyboard's
  stylus by this node's thread). :class:`bridge.nodes.servo_loop.ServoLoop`
  feeds it ``state``, ``constraints`` and ``gains`` from the bus and
  publishes ``cmd_vel``, ``force``, ``sample`` and ``status/haptic`` per
  servo tick (its module docstring has the wire format). No ``lfh run
  haptic`` is needed; button 2 re-centres the servo's mapping, button 1
  (``--ab-button``) switches the loop's blinded A/B set in this process.
* ``remote``: the fallback for split hosts, described below: the device
  publishes ``cmd_vel`` and renders the ``force`` that ``lfh run haptic``
  computes elsewhere.

Wire format (remote loop)
-------------------------
Publishes ``lfh/<robot>/cmd_vel`` (``VelocityCommand``: ``x_vd`` [m/s] in
the world frame ``frame_id``, stamped with the wall clock) at ``rate_hz``
(1 kHz by default, the haptic loop answers each one with a force) and
``lfh/<robot>/status/device``; subscribes ``lfh/<robot>/force``
(``Force``, world frame [N]) and renders it on the stylus. Device side: the
OpenHaptics HD C API (:class:`drivers.devices.haptic.OpenHapticsDevice`) or the
terminal (:class:`drivers.devices.keyboard.KeyboardDevice`).

Both loops publish ``lfh/<robot>/status/device``.

Address form
------------
``--rig RIG.toml`` (servo loop: the ``[haptic]`` and ``[gains]`` tables;
default the bundled simulated rig), ``--hd-lib PATH`` (default
``$LFH_HD_LIB`` or ``libHD.so`` on the loader's path) and ``--device NAME``
(default the default device) for ``touch``; the bus flags of
:func:`bridge.config.add_bus_arguments` for both.

Frames and units
----------------
Stylus positions are in the OpenHaptics device frame [mm] (x right, y up,
z towards the operator); :func:`lfh_casadi.loop.stylus.stylus_to_velocity` maps them
to ``x_vd`` with the neutral point, dead band, axis map (default world x =
-device z, y = -device x, z = device y: push forward to fly forward), scale
and speed limit of :class:`lfh_casadi.loop.stylus.StylusMapping`. The bus force is
mapped back with the transposed axis map, times ``force_scale``, clamped to
``max_force_n``.

Failsafes
---------
* **force stops** (haptic loop gone): the device renders zero once the last
  force is older than ``force_timeout_s`` (checked at the servo rate, so it
  holds even if this node's thread stalls); watchdog WARN.
* **non-finite or too large force**: zero / clamped to ``max_force_n``
  (counted as ``force/nonfinite``, ``force/clamped``).
* **device fault** (HD error, keyboard closed): one zero ``cmd_vel``, then
  silence (the haptic loop's device timeout sends the stop command);
  watchdog TRIPPED with the error.
* **exit**: a zero ``cmd_vel`` and zero force, then the device is released.

Blinded A/B
-----------
With ``ab_button`` (``--ab-button``) a press of button 1 publishes
:func:`bridge.nodes.haptic.switch_request` (``switch:toggle``) on
``lfh/<robot>/gains``: the haptic loop ramps to the other of its two gain
sets. The request names neither set, and this node subscribes only to
``force``, which carries no label: the operator cannot tell A from B.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bridge import messages as M
from bridge.config import BusSettings
from bridge.keys import Keys
from bridge.nodes.base import Node, RateMeter
from drivers.devices.haptic import HD_DEVICE_BUTTON_1, HD_DEVICE_BUTTON_2, HapticDevice
from drivers.errors import HapticDeviceError
from drivers.node_cli import add_run_arguments, driver_parser, run_driver, to_stderr
from lfh_casadi.errors import ValidationError
from lfh_casadi.loop.stylus import StylusMapping, force_to_device, stylus_to_velocity

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DeviceNodeSettings:
    """Settings of the device node."""

    #: cmd_vel publication rate [Hz]
    rate_hz: float = 1000.0
    #: stylus -> x_vd mapping (neutral point, dead band, axis map, scale, limit)
    mapping: StylusMapping = field(default_factory=StylusMapping)
    #: device force per bus force [1]
    force_scale: float = 1.0
    #: world frame of cmd_vel and of the expected force
    frame_id: str = "world"
    #: take the first stylus reading as the neutral point
    recentre_on_start: bool = False
    #: button 2 held re-centres the neutral point on the stylus
    recentre_button: bool = True
    #: a press of button 1 asks the haptic loop to switch its blinded A/B gain set
    ab_button: bool = False
    #: Python period of the servo loop's device thread work (buttons, keyboard) [s]
    servo_poll_s: float = 0.005

    def __post_init__(self) -> None:
        if not (isinstance(self.rate_hz, (int, float)) and math.isfinite(self.rate_hz)
                and 0 < self.rate_hz <= 5000):
            raise ValidationError("rate_hz", f"expected a rate in (0, 5000] Hz, "
                                             f"got {self.rate_hz!r}")
        if not isinstance(self.mapping, StylusMapping):
            raise ValidationError("mapping", f"expected a StylusMapping, got "
                                             f"{type(self.mapping).__name__}")
        if not (isinstance(self.force_scale, (int, float)) and math.isfinite(self.force_scale)
                and self.force_scale >= 0):
            raise ValidationError("force_scale", f"expected a finite number >= 0, "
                                                 f"got {self.force_scale!r}")


class DeviceNode(Node):
    """Stylus -> ``cmd_vel``, ``force`` -> stylus (see the module docstring).

    Parameters
    ----------
    keys
        The robot's keys.
    device
        The haptic device (not started; the node starts and stops it).
    settings
        Rate, mapping, force scale, frame.
    bus
        Bus session settings.
    name
        Node name (``status/<name>``).
    loop
        The servo loop (:class:`bridge.nodes.servo_loop.ServoLoop`; None: the
        remote loop). Its servo is ticked by ``runner``.
    runner
        The servo's runner: the device itself (:class:`ServoHapticsDevice`)
        or a :class:`TimedServo` fed the device's stylus by this node.
    """

    def __init__(self, keys: Keys, device: Any,
                 settings: DeviceNodeSettings = DeviceNodeSettings(),
                 bus: BusSettings | None = None, name: str = "device", *,
                 loop: Any = None, runner: Any = None) -> None:
        if (loop is None) != (runner is None):
            raise ValidationError("runner", "the servo loop needs its runner (and only it)")
        period = 1.0 / settings.rate_hz
        if loop is not None and runner is device:  # the device ticks the servo: buttons only
            period = max(period, settings.servo_poll_s)
        super().__init__(name, keys, bus, period_s=period)
        self.loop, self.runner = loop, runner
        self.device = device
        self.settings = settings
        self.mapping = settings.mapping
        self.rates = {k: RateMeter() for k in ("cmd_vel", "force")}
        self._cmd_pub: Any = None
        self._next_t = 0.0
        self._fault: str | None = None
        self._last_force_rx = -math.inf
        self._first = True
        self._gains_pub: Any = None
        self._button_1 = False
        self.last_vel_m_s = np.zeros(3)

    # -------------------------------------------------------------- lifecycle

    def start(self) -> None:
        """Start the device, then the bus node."""
        self.device.start()
        try:
            super().start()
        except BaseException:
            self.device.stop()
            raise

    def _declare(self, session: Any) -> None:
        self._next_t = time.monotonic()
        if self.loop is not None:
            self.loop.attach(self, session)
            if self.runner is not self.device:
                self.runner.start()
            self.loop.start()
            return
        self._cmd_pub = session.declare_publisher(self.keys.cmd_vel.key)
        if self.settings.ab_button:
            self._gains_pub = session.declare_publisher(self.keys.gains.key)
        self.subscribe(self.keys.force.key, self._on_force, "force")

    def _finish(self) -> None:
        if self.loop is not None:
            try:
                if self.runner is not self.device:
                    self.runner.stop()
            finally:
                self.device.stop()   # a servo device renders zero, then releases
                self.loop.close()    # the last records, a zero cmd_vel and force
                self.loop.servo.close()
            return
        try:
            self.device.command_force(np.zeros(3))
            self._publish(np.zeros(3))
        finally:
            self.device.stop()

    # -------------------------------------------------------------- loop

    def _next_delay(self, now: float) -> float:
        self._next_t += self.period_s
        if self._next_t < now - 10 * self.period_s:   # fell far behind: do not burst
            self._next_t = now
        return self._next_t - now

    def _publish(self, vel: np.ndarray) -> None:
        if self._cmd_pub is None:
            return
        msg = M.VelocityCommand(vel, np.zeros(3), time.time_ns(), self.settings.frame_id)
        self._cmd_pub.put(M.encode(msg))

    def _periodic(self, now: float) -> None:
        if self._fault is not None:
            return
        try:
            reading = self.device.read()
        except HapticDeviceError as exc:
            self._fault = str(exc)
            self.counters.add("fault/device")
            log.error("%s: device fault: %s; sending a zero command and going silent",
                      self.name, exc)
            if self.loop is not None:
                self.loop.send_stop()
            else:
                self._publish(np.zeros(3))
            return
        s = self.settings
        if (self._first and s.recentre_on_start) or (
                s.recentre_button and reading.buttons & HD_DEVICE_BUTTON_2):
            self.mapping = self.mapping.with_neutral(reading.pos_mm)
            if self.loop is not None:
                self.loop.servo.configure(self.loop.servo.settings, self.mapping)
            self.counters.add("recentre")
        self._first = False
        pressed = bool(reading.buttons & HD_DEVICE_BUTTON_1)
        if pressed and not self._button_1 and s.ab_button:
            self._request_switch()
        self._button_1 = pressed
        if self.loop is not None:
            if self.runner is not self.device:
                self.runner.set_stylus(reading.pos_mm)
            self.rates["cmd_vel"].tick()
            return
        vel = stylus_to_velocity(reading.pos_mm, self.mapping)
        self.last_vel_m_s = vel
        self._publish(vel)
        self.rates["cmd_vel"].tick()

    def _request_switch(self) -> None:
        """Ask the haptic loop for its other gain set (a label-free ``switch:toggle``)."""
        from bridge.nodes.haptic import switch_request

        self.counters.add("ab/switch_requests")
        if self.loop is not None:        # the loop is in this process
            self.loop.loop_gains.switch("toggle")
            return
        if self._gains_pub is None:
            return
        self._gains_pub.put(M.encode(switch_request("toggle", time.time_ns())))

    # -------------------------------------------------------------- force

    def _on_force(self, sample: Any) -> None:
        msg = self.decode_in_frame(sample, self.settings.frame_id, "force")
        if msg is None:
            return
        f_dev = force_to_device(msg.force_n, self.mapping, self.settings.force_scale)
        rendered = self.device.command_force(f_dev)
        if np.linalg.norm(rendered) < np.linalg.norm(f_dev) - 1e-12:
            self.counters.add("force/clamped")
        self._last_force_rx = time.monotonic()
        self.rates["force"].tick()

    # -------------------------------------------------------------- health

    def health(self) -> tuple[dict[str, float], int, str]:
        """Rates, watchdog and a one-line state for the status message."""
        now = time.monotonic()
        rates = {f"{k}_hz": m.rate(now) for k, m in self.rates.items()}
        for k, v in self.device.stats().items():
            if k.endswith("_hz"):
                rates[k] = max(0.0, float(v))
        if self._fault is not None:
            return rates, M.WATCHDOG_TRIPPED, f"device fault: {self._fault}"
        if self.loop is not None:
            last = self.loop.last
            if last is None:
                return rates, M.WATCHDOG_WARN, "no servo tick yet"
            v = last["x_vd"]
            return rates, M.WATCHDOG_OK, (f"servo loop: x_vd ({v[0]:.2f}, {v[1]:.2f}, "
                                          f"{v[2]:.2f}) m/s")
        age = now - self._last_force_rx
        if age > self.device.force_timeout_s:
            since = "ever" if math.isinf(age) else f"{age:.2f} s"
            return rates, M.WATCHDOG_WARN, f"no force from the haptic loop for {since}: zero force"
        v = self.last_vel_m_s
        return rates, M.WATCHDOG_OK, f"x_vd ({v[0]:.2f}, {v[1]:.2f}, {v[2]:.2f}) m/s"

    def status(self) -> M.Status:
        """Return the status, with the device's counters."""
        st = super().status()
        extra = {f"device/{k}": int(v) for k, v in self.device.stats().items()
                 if not k.endswith("_hz")}
        return M.Status(st.node, st.rates_hz, {**st.counters, **extra}, st.watchdog,
                        st.message, st.stamp_ns)


# ---------------------------------------------------------------- command line


def _add_mapping_arguments(p: argparse.ArgumentParser) -> None:
    d = StylusMapping()
    g = p.add_argument_group("stylus mapping")
    g.add_argument("--scale", type=float, default=d.scale_m_s_per_mm, metavar="M_S_PER_MM",
                   help=f"speed per mm past the dead band (default {d.scale_m_s_per_mm})")
    g.add_argument("--dead-band", type=float, default=d.dead_band_mm, metavar="MM",
                   help=f"dead band radius [mm] (default {d.dead_band_mm})")
    g.add_argument("--max-speed", type=float, default=d.max_speed_m_s, metavar="M_S",
                   help=f"speed limit [m/s] (default {d.max_speed_m_s})")
    g.add_argument("--axis-map", default=",".join(d.axis_map), metavar="AX,AX,AX",
                   help="world x,y,z <- signed device axes (default -z,-x,y)")
    g.add_argument("--neutral", default="0,0,0", metavar="X,Y,Z",
                   help="neutral stylus position [mm] (default 0,0,0)")
    g.add_argument("--dim", type=int, choices=(2, 3), default=3, help="2: no vertical command")
    g.add_argument("--recentre", action="store_true",
                   help="take the first stylus position as the neutral point")


def _mapping_from_args(args: argparse.Namespace) -> StylusMapping:
    try:
        neutral = tuple(float(v) for v in args.neutral.split(","))
    except ValueError as exc:
        raise ValidationError("neutral", f"expected X,Y,Z in mm, got {args.neutral!r}") from exc
    return StylusMapping(neutral, args.scale, args.dead_band, args.max_speed,  # type: ignore[arg-type]
                         tuple(args.axis_map.split(",")), args.dim)  # type: ignore[arg-type]


def build_parser(prog: str, keyboard: bool) -> argparse.ArgumentParser:
    """Build the ``lfh run touch`` / ``lfh run keyboard`` argument parser."""
    from bridge.config import add_bus_arguments

    p = driver_parser(prog, __doc__, "r1")
    if not keyboard:
        p.add_argument("--hd-lib", metavar="PATH",
                       help="OpenHaptics HD library (default $LFH_HD_LIB or libHD.so)")
        p.add_argument("--device", metavar="NAME", help="device name (default: the default)")
        p.add_argument("--max-force", type=float, default=3.0, metavar="N",
                       help="force clamp [N] (default 3.0)")
        p.add_argument("--force-scale", type=float, default=1.0,
                       help="device force per bus force (default 1.0)")
        p.add_argument("--force-timeout", type=float, default=0.05, metavar="S",
                       help="zero force after this long without a force message (default 0.05)")
        p.add_argument("--ab-button", action="store_true",
                       help="button 1 switches the haptic loop's blinded A/B gain set")
    p.add_argument("--rate", type=float, default=1000.0 if not keyboard else 200.0,
                   metavar="HZ", help="servo tick rate (keyboard's C timer; touch: the HD "
                                      "scheduler's nominal rate) or, remote loop, cmd_vel "
                                      "rate (default 1000; keyboard 200)")
    p.add_argument("--loop", choices=("servo", "remote"), default="servo",
                   help="servo: the haptic loop runs here, in C, in the device's thread "
                        "(default); remote: publish cmd_vel and render the force of lfh run "
                        "haptic elsewhere (split hosts)")
    p.add_argument("--rig", metavar="RIG.toml",
                   help="servo loop: the rig whose [haptic] and [gains] it uses (default: "
                        "the bundled simulated rig)")
    add_run_arguments(p)  # the stylus mapping group comes before the bus flags
    _add_mapping_arguments(p)
    add_bus_arguments(p)
    return p


def _run(argv: Sequence[str] | None, keyboard: bool) -> int:
    prog = "lfh run keyboard" if keyboard else "lfh run touch"
    args = build_parser(prog, keyboard).parse_args(argv)

    def build_node(args: argparse.Namespace, bus: BusSettings) -> DeviceNode:
        mapping = _mapping_from_args(args)
        settings = DeviceNodeSettings(args.rate, mapping,
                                      1.0 if keyboard else args.force_scale,
                                      recentre_on_start=args.recentre,
                                      ab_button=getattr(args, "ab_button", False))
        if args.loop == "servo":
            return servo_device_node(args, bus, settings, keyboard)
        device: HapticDevice
        if keyboard:
            from drivers.devices.keyboard import KeyboardDevice

            device = KeyboardDevice()
        else:
            from drivers.devices.haptic import OpenHapticsDevice

            device = OpenHapticsDevice(args.hd_lib, args.device, args.max_force,
                                       args.force_timeout)
        return DeviceNode(Keys(args.robot), device, settings, bus)

    return run_driver(args, build_node, (HapticDeviceError, ValidationError, OSError),
                      to_stderr(prog))


def servo_device_node(args: argparse.Namespace, bus: BusSettings,
                      settings: DeviceNodeSettings, keyboard: bool) -> DeviceNode:
    """Return the device node of the servo loop (``--loop servo``; see the module docstring)."""
    from bridge.nodes.servo_loop import ServoLoop, read_rig_loop, servo_settings
    from drivers.devices.servo_device import ServoHapticsDevice, TimedServo
    from lfh_casadi.loop.servo import Servo

    if args.rig is None:
        from importlib.resources import files

        rig_path = str(files("lfh_casadi") / "data" / "sim-rig.toml")
    else:
        rig_path = args.rig
    haptic, gains = read_rig_loop(rig_path)
    if settings.mapping.dim != haptic.dim:
        raise ValidationError("dim", f"--dim {settings.mapping.dim} differs from the rig's "
                                     f"haptic.dim {haptic.dim}")
    device_max = 3.0 if keyboard else args.max_force
    servo = Servo(servo_settings(haptic, force_scale=settings.force_scale,
                                 device_max_force_n=device_max, ring_capacity=1 << 14),
                  settings.mapping)
    try:
        if keyboard:
            from drivers.devices.keyboard import KeyboardDevice

            device: Any = KeyboardDevice()
            runner: Any = TimedServo(servo, settings.rate_hz)
        else:
            device = runner = ServoHapticsDevice(servo, args.hd_lib, args.device,
                                                 rate_hz=settings.rate_hz)
        loop = ServoLoop(Keys(args.robot), gains, haptic, servo, runner_stats=runner.stats)
    except BaseException:
        servo.close()
        raise
    return DeviceNode(Keys(args.robot), device, settings, bus, loop=loop, runner=runner)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the Touch (OpenHaptics) device node until Ctrl-C / SIGTERM."""
    return _run(argv, keyboard=False)


def main_keyboard(argv: Sequence[str] | None = None) -> int:
    """Run the keyboard device node until Ctrl-C / SIGTERM."""
    return _run(argv, keyboard=True)


if __name__ == "__main__":
    import sys as _sys

    _keyboard = len(_sys.argv) > 1 and _sys.argv[1] == "--keyboard"
    raise SystemExit(main_keyboard(_sys.argv[2:]) if _keyboard else main())
