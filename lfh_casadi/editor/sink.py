"""Where the editor can send the edited force to be felt: the :class:`ForceSink` interface.

The editor (``b`` key, :meth:`~lfh_casadi.editor.view.AnnotateView.toggle_replay`)
plays the edited force ``rho_hat F0`` from the cursor on through a sink and
moves its cursor along at the sink's speed. The editor never builds a sink:
the command line does (``lfh annotate --replay ENDPOINT`` injects
:class:`bridge.replay.ForceReplay`, which publishes on the robot's force key
for the haptic device) and passes it to the view; without one, ``b`` says
that replay is off.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class ForceSink(Protocol):
    """Plays a force trajectory at its recorded timing (e.g. on a haptic device).

    Attributes
    ----------
    speed
        Playback speed (1: the recorded timing); the editor's cursor follows it.
    """

    speed: float

    @property
    def running(self) -> bool:
        """A trajectory is being played."""
        ...

    @property
    def target(self) -> str:
        """Where the force goes, for the editor's status line (e.g. a bus key)."""
        ...

    def start(self, t: np.ndarray, force_n: np.ndarray, *, rho_hat: np.ndarray | None = None,
              force0_n: np.ndarray | None = None) -> None:
        """Play ``force_n[j]`` at ``(t[j] - t[0]) / speed`` from now (a running play stops).

        Parameters
        ----------
        t
            (K,) sample times [s], increasing.
        force_n
            (K, 2) or (K, 3) forces [N].
        rho_hat, force0_n
            (K,) the editor's scale and (K, 2|3) the recorded forces the played ones
            come from (``force_n = rho_hat F0``), for a sink that also shows them
            (e.g. on the bus's ``replay`` key); a sink may ignore them.
        """
        ...

    def stop(self) -> None:
        """Stop playing; the device is left with a zero force."""
        ...
