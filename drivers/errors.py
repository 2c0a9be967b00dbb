"""Exceptions of the drivers (vehicles, devices, motion capture, simulator): one root.

Every driver error is a :class:`DriverError`, itself an
:class:`~lfh_casadi.errors.LfhError`. The specific ones carry fields (what
was sent, how long was waited, who the peer was) and double as the matching
builtin where one fits, so callers may catch either:

* :class:`MissingExtra` (an ``ImportError``): an optional dependency is not
  installed; the message names the extra to install;
* :class:`DriverTimeout` (a ``TimeoutError``): a vehicle, server or simulator
  did not answer in time;
* :class:`LinkLost` (a ``ConnectionError``): a connection is gone (closed,
  refused, reset, or silent for too long);
* :class:`CommandRejected`: a vehicle answered a command with an error;
* :class:`ProtocolError` (a ``ValueError``): a peer's packet breaks its wire
  format; :class:`RpcError`: a msgpack-rpc call returned an error;
* :class:`HapticDeviceError`: root of the haptic-device errors
  (:class:`HdLibraryNotFound`, an ``OSError``, and :class:`HdError`);
* :class:`RenderingUnavailable` and :class:`RenderError` (``RuntimeError``):
  the simulator's offscreen rendering cannot work here, or one frame failed.
"""

from __future__ import annotations

from lfh_casadi.errors import LfhError

__all__ = [
    "DriverError", "MissingExtra", "DriverTimeout", "LinkLost", "CommandRejected",
    "ProtocolError", "RpcError", "HapticDeviceError", "HdLibraryNotFound", "HdError",
    "RenderingUnavailable", "RenderError",
]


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
    """A vehicle, server or simulator did not answer in time.

    Parameters
    ----------
    what
        What was waited for (``"reply to 'takeoff'"``, ``"HEARTBEAT"``,
        ``"NAT_SERVERINFO"``, ``"reply to 'simGetImages'"``).
    timeout_s
        How long was waited in total [s].
    peer
        The peer's address, for the message (``"127.0.0.1:41451"``).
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
                         "vehicle or server is on and reachable and that the addresses and "
                         "ports are right")


class LinkLost(DriverError, ConnectionError):
    """The connection to a peer is gone: closed, refused, reset, or silent for too long.

    Parameters
    ----------
    peer
        The peer's address (``"127.0.0.1:41451"``) or name.
    reason
        What happened (``"connection refused"``, ``"closed by peer"``,
        ``"no HEARTBEAT for 3.2 s"``).
    silent_s
        How long the peer has been silent [s], when silence is the reason.
    """

    def __init__(self, peer: str, reason: str, silent_s: float | None = None) -> None:
        self.peer = peer
        self.reason = reason
        self.silent_s = None if silent_s is None else float(silent_s)
        super().__init__(f"connection to {peer} lost: {reason}")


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


class ProtocolError(DriverError, ValueError):
    """A packet or message from a peer does not follow the wire format.

    Parameters
    ----------
    what
        The packet kind (``"NAT_FRAMEOFDATA"``, ``"msgpack-rpc response"``).
    detail
        What was received and what was expected.
    """

    def __init__(self, what: str, detail: str) -> None:
        self.what = what
        self.detail = detail
        super().__init__(f"malformed {what}: {detail}")


class RpcError(DriverError):
    """A msgpack-rpc call returned an error object.

    Parameters
    ----------
    method
        The method called.
    error
        The error object the server sent (usually a string).
    """

    def __init__(self, method: str, error: object) -> None:
        self.method = method
        self.error = error
        super().__init__(f"RPC {method!r} failed on the server: {error!r}")


class HapticDeviceError(DriverError):
    """Root of the haptic-device errors."""


class HdLibraryNotFound(HapticDeviceError, OSError):
    """The OpenHaptics HD library could not be loaded.

    Parameters
    ----------
    path
        The library name or path that was tried (e.g. ``"libHD.so"``).
    reason
        What the loader said.
    """

    def __init__(self, path: str, reason: str) -> None:
        self.path = path
        self.reason = reason
        super().__init__(
            f"cannot load the OpenHaptics HD library {path!r} ({reason}); install the "
            "OpenHaptics runtime and the Touch device driver, or pass the library's path "
            "(--hd-lib /opt/OpenHaptics/lib/libHD.so, or LFH_HD_LIB)")


class HdError(HapticDeviceError):
    """An HD API call reported an error (``hdGetError()``).

    Parameters
    ----------
    call
        The HD call after which the error was read (``"hdInitDevice"``).
    code
        ``HDErrorInfo.errorCode`` (e.g. ``0x0302``, ``HD_COMM_ERROR``).
    internal
        ``HDErrorInfo.internalErrorCode`` (device-specific).
    text
        ``hdGetErrorString(code)`` if the library has it, else the name we know.
    """

    def __init__(self, call: str, code: int, internal: int = 0, text: str = "") -> None:
        self.call = call
        self.code = int(code)
        self.internal = int(internal)
        self.text = text
        super().__init__(f"{call} failed: HD error 0x{self.code:04x} {text} "
                         f"(internal {self.internal}); check that the device is plugged in, "
                         "calibrated and not opened by another program")


class RenderingUnavailable(DriverError, RuntimeError):
    """Offscreen rendering cannot work here (missing libraries, wrong MUJOCO_GL, no mujoco).

    Parameters
    ----------
    message
        What is missing and how to install it.
    missing
        Debian packages to install (may be empty when the cause is not a library).
    """

    def __init__(self, message: str, missing: tuple[str, ...] = ()) -> None:
        self.missing = missing
        super().__init__(message)


class RenderError(DriverError, RuntimeError):
    """A frame could not be rendered (the context could not be bound here, or GL failed).

    Parameters
    ----------
    message
        What failed.
    thread
        Name of the thread that tried to render.
    """

    def __init__(self, message: str, thread: str) -> None:
        self.thread = thread
        super().__init__(message)
