"""Exceptions of the drone drivers, under the project's root :class:`LfhError`.

Every driver error is a :class:`DriverError`; the specific ones carry fields
(what was sent, how long was waited) and double as the matching builtin
(:class:`DriverTimeout` is a :class:`TimeoutError`, :class:`LinkLost` a
:class:`ConnectionError`, :class:`MissingExtra` an :class:`ImportError`), so
callers may catch either.
"""

from __future__ import annotations

from lfh_casadi.errors import LfhError


class DriverError(LfhError):
    """Root of the errors a driver raises on purpose."""


class MissingExtra(DriverError, ImportError):
    """An optional dependency of a driver is not installed.

    Parameters
    ----------
    module
        The module that failed to import (e.g. ``"pymavlink"``).
    extra
        The setup.cfg extra that provides it (e.g. ``"mavlink"``).
    """

    def __init__(self, module: str, extra: str) -> None:
        self.module = module
        self.extra = extra
        super().__init__(f"this driver needs {module!r}, which is not installed; "
                         f"install it with: pip install -e '.[{extra}]'")


class DriverTimeout(DriverError, TimeoutError):
    """A vehicle did not answer in time.

    Parameters
    ----------
    what
        What was waited for (e.g. ``"reply to 'takeoff'"``, ``"HEARTBEAT"``).
    timeout_s
        How long was waited in total [s].
    peer
        The address of the vehicle, for the message.
    attempts
        How many times the request was sent.
    """

    def __init__(self, what: str, timeout_s: float, peer: str = "", attempts: int = 1) -> None:
        self.what = what
        self.timeout_s = float(timeout_s)
        self.peer = peer
        self.attempts = int(attempts)
        at = f" from {peer}" if peer else ""
        tries = f" after {attempts} attempts" if attempts > 1 else ""
        super().__init__(f"no {what}{at} within {timeout_s:.2f} s{tries}; check that the "
                         f"vehicle is on, reachable and the addresses/ports are right")


class CommandRejected(DriverError):
    """The vehicle answered a command with an error.

    Parameters
    ----------
    command
        The command sent (``"takeoff"``, ``"MAV_CMD_COMPONENT_ARM_DISARM"``).
    reply
        What the vehicle answered (``"error Not joystick"``, ``"MAV_RESULT_DENIED"``).
    """

    def __init__(self, command: str, reply: str) -> None:
        self.command = command
        self.reply = reply
        super().__init__(f"vehicle rejected {command!r}: {reply!r}")


class LinkLost(DriverError, ConnectionError):
    """The vehicle stopped sending (no state / heartbeat for too long).

    Parameters
    ----------
    what
        The stream that stopped (``"state packets"``, ``"HEARTBEAT"``).
    silent_s
        How long it has been silent [s].
    """

    def __init__(self, what: str, silent_s: float) -> None:
        self.what = what
        self.silent_s = float(silent_s)
        super().__init__(f"no {what} from the vehicle for {silent_s:.1f} s; link lost")
