"""Exceptions of the haptic-device, motion-capture and simulator drivers.

They sit under :class:`drivers.errors.DriverError` (and so under the
project's root :class:`~lfh_casadi.errors.LfhError`); a missing optional
dependency is :class:`drivers.errors.MissingExtra`, an ``ImportError`` naming
the extra to install. Each error doubles as the matching builtin where one
fits (:class:`PeerTimeout` is a :class:`TimeoutError`, :class:`PeerLost` a
:class:`ConnectionError`), so callers may catch either.
"""

from __future__ import annotations

from drivers.errors import DriverError, MissingExtra

__all__ = [
    "DriverError", "MissingExtra", "HapticDeviceError", "HdLibraryNotFound", "HdError",
    "ProtocolError", "PeerTimeout", "PeerLost", "RpcError",
]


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


class PeerTimeout(DriverError, TimeoutError):
    """A peer (mocap server, simulator) did not answer in time.

    Parameters
    ----------
    what
        What was waited for (``"NAT_SERVERINFO"``, ``"reply to 'simGetImages'"``).
    timeout_s
        How long was waited [s].
    peer
        The peer's address (``"127.0.0.1:41451"``).
    """

    def __init__(self, what: str, timeout_s: float, peer: str) -> None:
        self.what = what
        self.timeout_s = float(timeout_s)
        self.peer = peer
        super().__init__(f"no {what} from {peer} within {timeout_s:.2f} s; check that the "
                         "server runs and the address and ports are right")


class PeerLost(DriverError, ConnectionError):
    """The connection to a peer is gone (closed, refused or reset).

    Parameters
    ----------
    peer
        The peer's address.
    reason
        What happened (``"connection refused"``, ``"closed by peer"``).
    """

    def __init__(self, peer: str, reason: str) -> None:
        self.peer = peer
        self.reason = reason
        super().__init__(f"connection to {peer} lost: {reason}")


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
