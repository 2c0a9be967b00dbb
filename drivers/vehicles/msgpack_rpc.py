"""msgpack-rpc over TCP (the protocol of rpclib, which AirSim's API server speaks).

Wire format
-----------
One TCP connection; a request is the msgpack array ``[0, msgid, method,
params]``, a response ``[1, msgid, error, result]`` (``error`` nil on
success). Calls may be pipelined; responses are matched by ``msgid``.
:meth:`MsgpackRpcClient.call` waits for its response (bounded);
:meth:`MsgpackRpcClient.notify_call` does not (its response is discarded).

Errors: a refused or lost connection is :class:`~drivers.errors.LinkLost`,
no response in time :class:`~drivers.errors.DriverTimeout` (the connection
stays up), an error object from the server :class:`~drivers.errors.RpcError`,
a broken stream :class:`~drivers.errors.ProtocolError`.

Optional dependency: the ``msgpack`` package (``pip install -e '.[airsim]'``).
"""

from __future__ import annotations

import itertools
import socket
import threading
from collections.abc import Sequence
from typing import Any

from drivers.errors import DriverTimeout, LinkLost, MissingExtra, ProtocolError, RpcError


def _msgpack() -> Any:
    try:
        import msgpack
    except ImportError as exc:
        raise MissingExtra("msgpack", "airsim") from exc
    return msgpack


class _Pending:
    __slots__ = ("event", "error", "result", "method")

    def __init__(self, method: str) -> None:
        self.event = threading.Event()
        self.error: Any = None
        self.result: Any = None
        self.method = method


class MsgpackRpcClient:
    """One msgpack-rpc TCP connection, owning its socket and reader thread.

    Parameters
    ----------
    host, port
        The server.
    timeout_s
        Default wait for a response [s]; also the connect timeout.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 41451,
                 timeout_s: float = 2.0) -> None:
        self.host = host
        self.port = int(port)
        self.timeout_s = float(timeout_s)
        self._msgpack = _msgpack()
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._ids = itertools.count(1)
        self._pending: dict[int, _Pending] = {}
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._closed_reason: str | None = "not connected"
        self.late_errors = 0

    @property
    def peer(self) -> str:
        """``host:port``."""
        return f"{self.host}:{self.port}"

    @property
    def connected(self) -> bool:
        """Whether the connection is up."""
        return self._closed_reason is None

    @property
    def closed_reason(self) -> str | None:
        """Why the connection is down (``None`` while up)."""
        return self._closed_reason

    def connect(self) -> None:
        """Open the TCP connection and start the reader.

        Raises
        ------
        LinkLost
            If the server refuses or does not accept within ``timeout_s``.
        """
        self.close()
        try:
            sock = socket.create_connection((self.host, self.port), timeout=self.timeout_s)
        except OSError as exc:
            self._closed_reason = f"connect failed: {exc}"
            raise LinkLost(self.peer, f"connect failed: {exc}") from exc
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(None)
        self._sock = sock
        self._closed_reason = None
        self._thread = threading.Thread(target=self._reader, args=(sock,), name="lfh-rpc",
                                        daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Close the connection; pending calls fail with :class:`LinkLost`."""
        sock, self._sock = self._sock, None
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            sock.close()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(1.0)
        self._thread = None
        self._fail_all("closed")

    def __enter__(self) -> MsgpackRpcClient:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _fail_all(self, reason: str) -> None:
        with self._lock:
            if self._closed_reason is None:
                self._closed_reason = reason
            pending, self._pending = self._pending, {}
        for p in pending.values():
            p.error = LinkLost(self.peer, reason)
            p.event.set()

    def _reader(self, sock: socket.socket) -> None:
        unpacker = self._msgpack.Unpacker(raw=False, max_buffer_size=256 * 2**20)
        reason = "closed by peer"
        try:
            while True:
                chunk = sock.recv(1 << 20)
                if not chunk:
                    break
                unpacker.feed(chunk)
                for msg in unpacker:
                    self._dispatch(msg)
        except OSError as exc:
            reason = f"connection error: {exc}"
        except (ValueError, ProtocolError, self._msgpack.UnpackException) as exc:
            reason = f"bad msgpack-rpc stream: {exc}"
        self._fail_all(reason)

    def _dispatch(self, msg: Any) -> None:
        if not isinstance(msg, (list, tuple)) or len(msg) != 4 or msg[0] != 1:
            raise ProtocolError("msgpack-rpc response", f"expected [1, msgid, error, result], "
                                                        f"got {str(msg)[:80]}")
        _, msgid, error, result = msg
        with self._lock:
            p = self._pending.pop(msgid, None)
        if p is None:
            return                                   # a call we did not wait for
        p.error, p.result = error, result
        p.event.set()

    def _send(self, method: str, params: Sequence[Any], track: bool) -> _Pending | None:
        sock = self._sock
        if sock is None or self._closed_reason is not None:
            raise LinkLost(self.peer, self._closed_reason or "not connected")
        msgid = next(self._ids) & 0xFFFFFFFF
        pending = _Pending(method) if track else None
        if pending is not None:
            with self._lock:
                self._pending[msgid] = pending
        data = self._msgpack.packb([0, msgid, method, list(params)], use_bin_type=True)
        try:
            with self._send_lock:
                sock.sendall(data)
        except OSError as exc:
            self._fail_all(f"send failed: {exc}")
            raise LinkLost(self.peer, f"send failed: {exc}") from exc
        return pending

    def call(self, method: str, *params: Any, timeout_s: float | None = None) -> Any:
        """Call ``method`` and wait for its result.

        Raises
        ------
        DriverTimeout
            No response within ``timeout_s`` (the connection stays up).
        LinkLost
            The connection is or went down.
        RpcError
            The server answered with an error.
        """
        p = self._send(method, params, track=True)
        assert p is not None
        wait = self.timeout_s if timeout_s is None else timeout_s
        if not p.event.wait(wait):
            with self._lock:
                for k, v in list(self._pending.items()):
                    if v is p:
                        del self._pending[k]
            raise DriverTimeout(f"reply to {method!r}", wait, self.peer)
        if isinstance(p.error, LinkLost):
            raise p.error
        if p.error is not None:
            raise RpcError(method, p.error)
        return p.result

    def notify_call(self, method: str, *params: Any) -> None:
        """Send a request without waiting; its response is discarded when it comes."""
        self._send(method, params, track=False)
