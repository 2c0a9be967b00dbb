"""Live refit for the editor: what it asks for, what it draws, and who runs it in the background.

After an edit the editor asks for the gains a fit would give for the edits
as they are now, and draws the force ``|F(Θ̂)|`` those gains give beside
the wish and the nominal force, with the gains per group.  The editor does
not fit: a :class:`Refitter` does (``lfh annotate --refit VARIANT`` injects
one built from :mod:`lfh_casadi.fit.refit`).

* :class:`RefitRequest`: the edits of one model version (and the GP mean the
  model already has at every sample);
* :class:`RefitResult`: the fitted gains per group and the exact force at
  every sample;
* :class:`BackgroundRefit`: one worker thread that waits for
  :data:`DEBOUNCE_S` of quiet after the last request, runs the refitter on
  the newest edits only, and keeps a result only if no newer request came
  meanwhile (a stale result is dropped, never drawn); an exception becomes
  a message, the editor keeps running;
* :class:`ProcessRefitter`: runs a refitter in a child process.  CasADi
  holds the GIL while Ipopt and the QP maps run (measured: the main
  thread waited up to 90 ms during an in-thread fit), so the command line
  runs the fit in a child process and the worker thread only waits on a
  pipe.

The view polls :meth:`BackgroundRefit.take` from a GUI timer (matplotlib
may be drawn from its own thread only).
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from lfh_casadi.errors import LfhError
from lfh_casadi.session.model import Annotations

log = logging.getLogger(__name__)

#: quiet time [s] after the last edit before a refit starts: longer than a key
#: repeat (30-50 ms) or a slider drag's steps, and short enough that a refit of
#: about 0.25 s on a 10^4-sample flight is drawn within 0.5 s of the last edit
DEBOUNCE_S = 0.1
#: niceness the refit's child process adds to its own: on a busy machine the
#: editor's key and mouse events win the CPU over the background refit
CHILD_NICE = 10


@dataclass(frozen=True)
class RefitRequest:
    """The edits of one version of the editor's model."""

    #: :attr:`~lfh_casadi.editor.model.AnnotationModel.version` the edits belong to
    version: int
    annotations: Annotations
    #: (N,) GP mean of the edits at every sample (the model keeps it incrementally)
    rho_hat: np.ndarray | None = None


@dataclass
class RefitResult:
    """Fitted gains of one request and the exact force they give."""

    #: the request's model version
    version: int
    variant: str
    group_names: tuple[str, ...]
    #: (G, 2) gains ``(k1, k2)`` per group
    theta: np.ndarray
    #: (N, d) exact force [N] at ``theta`` at every sample
    force_n: np.ndarray
    #: groups with their own fitted gains (the others keep ``theta0``)
    learned_groups: list[str]
    #: MSE [N²] of ``theta`` and of ``theta0`` against the wish, on the informative samples
    mse: float
    nominal_mse: float
    #: wall time of the refit [s]
    seconds: float
    info: dict = field(default_factory=dict)

    @property
    def norm_n(self) -> np.ndarray:
        """(N,) ``|F(Θ̂)|`` [N]."""
        return np.linalg.norm(self.force_n, axis=1)

    @property
    def mse_reduction_pct(self) -> float:
        """``100 (1 - mse / nominal_mse)`` (0 when the nominal MSE is 0)."""
        return 100.0 * (1.0 - self.mse / self.nominal_mse) if self.nominal_mse > 0 else 0.0

    @property
    def gains(self) -> dict[str, tuple[float, float]]:
        """``{group: (k1, k2)}`` of every group."""
        return {g: (float(a), float(b))
                for g, (a, b) in zip(self.group_names, self.theta, strict=True)}


@runtime_checkable
class Refitter(Protocol):
    """Fits the gains to one request (blocking; run by :class:`BackgroundRefit`)."""

    def __call__(self, request: RefitRequest) -> RefitResult:
        """Return the fitted gains and the force for ``request``'s edits."""
        ...


class RefitError(LfhError):
    """A refit could not run (e.g. its process ended)."""


@dataclass(frozen=True)
class RefitFailure:
    """A refit of ``version`` raised; ``message`` says what happened."""

    version: int
    message: str


class BackgroundRefit:
    """Runs a :class:`Refitter` in one worker thread: debounced, newest edits only.

    Parameters
    ----------
    refitter
        The blocking refit (e.g. a :class:`ProcessRefitter`).
    variant
        Name shown in the window (e.g. ``"topk"``).
    debounce_s
        Quiet time [s] after the last request before a refit starts.

    A result is kept only if its request is still the newest when it
    finishes; :meth:`take` hands it over once.  A refit cannot be
    interrupted: a request during a refit waits for it, then for its own
    quiet time.
    """

    def __init__(self, refitter: Refitter | Callable[[RefitRequest], RefitResult],
                 variant: str = "", debounce_s: float = DEBOUNCE_S) -> None:
        if not debounce_s >= 0:
            raise RefitError(f"debounce_s must be >= 0, got {debounce_s!r}")
        self.refitter = refitter
        self.variant = variant
        self.debounce_s = float(debounce_s)
        self._cond = threading.Condition()
        self._pending: RefitRequest | None = None   # newest request not started yet
        self._asked_at = 0.0                        # perf_counter of the newest request
        self._newest = -1                           # version of the newest request
        self._ready: RefitResult | RefitFailure | None = None
        self._running: int | None = None            # version being refitted
        self._closed = False
        #: refits run, and how many of their results were dropped as stale
        self.runs = 0
        self.dropped = 0
        self._thread = threading.Thread(target=self._work, name="lfh-refit", daemon=True)
        self._thread.start()

    # -------------------------------------------------------- GUI thread

    def request(self, request: RefitRequest) -> None:
        """Ask for a refit of ``request`` (supersedes any older one not yet finished)."""
        with self._cond:
            self._pending = request
            self._newest = request.version
            self._asked_at = time.perf_counter()
            if self._ready is not None and self._ready.version != request.version:
                self._ready = None
            self._cond.notify_all()

    def take(self) -> RefitResult | RefitFailure | None:
        """Return the newest finished result once (None: nothing new)."""
        with self._cond:
            out, self._ready = self._ready, None
            return out

    @property
    def busy(self) -> bool:
        """A request is waiting or being refitted."""
        with self._cond:
            return self._pending is not None or self._running is not None

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the newest request's result (or failure) is ready; False on timeout."""
        end = None if timeout is None else time.perf_counter() + timeout
        with self._cond:
            while self._ready is None or self._ready.version != self._newest:
                left = None if end is None else end - time.perf_counter()
                if (left is not None and left <= 0) or self._closed:
                    return False
                self._cond.wait(left)
            return True

    def close(self, timeout: float = 2.0) -> None:
        """Stop the worker (a running refit is waited for up to ``timeout`` [s])."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join(timeout)
        close = getattr(self.refitter, "close", None)
        if close is not None:
            close()

    # ------------------------------------------------------ worker thread

    def _next(self) -> RefitRequest | None:
        with self._cond:
            while not self._closed:
                if self._pending is None:
                    self._cond.wait()
                    continue
                quiet = self._asked_at + self.debounce_s - time.perf_counter()
                if quiet > 0:
                    self._cond.wait(quiet)
                    continue
                req, self._pending = self._pending, None
                self._running = req.version
                return req
            return None

    def _work(self) -> None:
        while True:
            req = self._next()
            if req is None:
                return
            try:
                out: RefitResult | RefitFailure = self.refitter(req)
                out.version = req.version
            except Exception as exc:  # shown in the window; the editor keeps running
                log.warning("refit of version %d failed: %s", req.version, exc)
                out = RefitFailure(req.version, f"{type(exc).__name__}: {exc}")
            with self._cond:
                self.runs += 1
                self._running = None
                if req.version == self._newest:
                    self._ready = out
                else:
                    self.dropped += 1
                self._cond.notify_all()


# ------------------------------------------------------------ child process

def _serve(fd_in: int, fd_out: int) -> None:
    """Child process: read ``sys.path`` and the refitter's spec, build it, answer requests.

    Requests end with ``None`` or the end of the pipe.
    """
    import signal
    from multiprocessing.connection import Connection

    signal.signal(signal.SIGINT, signal.SIG_IGN)   # ctrl+c in the terminal is the editor's
    try:
        os.nice(CHILD_NICE)
    except (AttributeError, OSError):   # no nice here: run at the editor's priority
        pass
    conn_in, conn_out = Connection(fd_in, writable=False), Connection(fd_out, readable=False)
    try:
        sys.path[:0] = [p for p in conn_in.recv() if p not in sys.path]
        factory, args, kwargs = conn_in.recv()
        refit = factory(*args, **kwargs)
        conn_out.send(("ready", None))
    except Exception as exc:
        conn_out.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    while True:
        try:
            req = conn_in.recv()
        except (EOFError, OSError):
            return
        if req is None:
            return
        try:
            conn_out.send(("ok", refit(req)))
        except Exception as exc:
            conn_out.send(("error", f"{type(exc).__name__}: {exc}"))


class ProcessRefitter:
    """A refitter run in a child process, built there by ``factory(*args, **kwargs)``.

    The child is a fresh interpreter (``sys.executable``, this process's
    ``sys.path``; nothing of the GUI process is inherited and the caller's
    ``__main__`` is not imported again) at :data:`CHILD_NICE` lower
    priority, started at once; the first call sends it the spec, and it
    builds the refitter.  Each call sends the request and waits for the
    answer, releasing the GIL.  A child that died is started again on the
    next call.

    Parameters
    ----------
    factory
        Importable (picklable) callable returning a :class:`Refitter`, e.g. a class.
    args, kwargs
        Its arguments (pickled to the child once per start).
    """

    def __init__(self, factory: Callable[..., Refitter], *args, **kwargs) -> None:
        self._spec = (factory, args, kwargs)
        self._proc: subprocess.Popen | None = None
        self._send = None   # Connection to the child's requests
        self._recv_conn = None
        self._ready = False
        self._lock = threading.Lock()
        self._start()

    @property
    def pid(self) -> int | None:
        """Process id of the child (None: not running)."""
        return None if self._proc is None else self._proc.pid

    @property
    def alive(self) -> bool:
        """The child runs."""
        return self._proc is not None and self._proc.poll() is None

    def _start(self) -> None:
        from multiprocessing.connection import Connection

        req_r, req_w = os.pipe()    # parent -> child
        ans_r, ans_w = os.pipe()    # child -> parent
        code = f"from lfh_casadi.editor.refit import _serve; _serve({req_r}, {ans_w})"
        try:
            self._proc = subprocess.Popen([sys.executable, "-c", code], pass_fds=(req_r, ans_w),
                                          stdin=subprocess.DEVNULL, close_fds=True)
        finally:
            os.close(req_r)
            os.close(ans_w)
        self._send = Connection(req_w, readable=False)
        self._recv_conn = Connection(ans_r, writable=False)
        self._ready = False   # the spec is sent by the first call (not by the GUI thread)

    def _recv(self):
        try:
            return self._recv_conn.recv()
        except (EOFError, OSError):
            code = self._proc.poll() if self._proc is not None else None
            self._stop()
            raise RefitError(f"the refit process ended (exit code {code}); it is started "
                             "again on the next edit") from None

    def __call__(self, request: RefitRequest) -> RefitResult:
        """Send ``request`` to the child and return its answer."""
        with self._lock:
            if not self.alive or self._send is None:
                self._stop()
                self._start()
            if not self._ready:
                try:
                    self._send.send(list(sys.path))
                    self._send.send(self._spec)
                except (BrokenPipeError, OSError):
                    self._stop()
                    raise RefitError("the refit process ended at its start") from None
                kind, msg = self._recv()
                if kind != "ready":
                    self._stop()
                    raise RefitError(f"the refit could not start: {msg}")
                self._ready = True
            try:
                self._send.send(request)
            except (BrokenPipeError, OSError):
                self._stop()
                raise RefitError("the refit process ended; it is started again on the next "
                                 "edit") from None
            kind, out = self._recv()
            if kind != "ok":
                raise RefitError(out)
            return out

    def _stop(self, timeout: float = 1.0) -> None:
        if self._send is not None:
            try:
                self._send.send(None)
            except (BrokenPipeError, OSError):
                pass
            self._send.close()
            self._send = None
        if self._recv_conn is not None:
            self._recv_conn.close()
            self._recv_conn = None
        if self._proc is not None:
            try:
                self._proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self._proc.terminate()
                try:
                    self._proc.wait(timeout)
                except subprocess.TimeoutExpired:
                    self._proc.kill()
                    self._proc.wait()
            self._proc = None

    def close(self, timeout: float = 2.0) -> None:
        """Stop the child process (ended at once if a refit still runs after ``timeout`` [s])."""
        if self._lock.acquire(timeout=timeout):
            try:
                self._stop()
            finally:
                self._lock.release()
        elif self._proc is not None:   # a refit hangs: end the child (the call then raises)
            self._proc.terminate()
