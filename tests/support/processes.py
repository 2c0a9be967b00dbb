"""Driver processes for the tests: ``python -m <module>`` from the repository root."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager

from tests.support import REPO_ROOT


@contextmanager
def module_process(module: str, *args: str) -> Iterator[subprocess.Popen]:
    """Run ``python -m module args`` (output captured); kill it if the block leaves it running.

    Parameters
    ----------
    module
        The module to run, e.g. ``"drivers.vehicles.tello_node"``.
    *args
        Its command line.

    Yields
    ------
    subprocess.Popen
        The running process (text output, stderr merged into stdout).
    """
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", module, *args], cwd=REPO_ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


def sigterm(proc: subprocess.Popen, timeout_s: float = 10.0) -> str:
    """Send SIGTERM, wait for the exit (bounded); the process's output."""
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=timeout_s)
    return out


def interrupt_all(*procs: subprocess.Popen, timeout_s: float = 30.0) -> None:
    """Ctrl-C (SIGINT) every process still running, then wait for each; kill what hangs."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for p in procs:
        try:
            p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)
