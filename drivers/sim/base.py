"""The simulator interface: what a simulated drone offers the haptic loop and the bus.

A simulator owns one world (labelled obstacles), one drone and one onboard
camera.  It advances in fixed steps of ``dt`` seconds; at every step the
drone executes the commanded velocity ``x_vd`` (the operator's command: the
haptic force only advises), and the simulator can report the constraint rows
of its safety representation at the current state and render the camera.

Frames and units (world: ENU-like, x east, y north, z up; metres, seconds):

* ``SimState.x_p`` position [m], ``x_v`` velocity [m/s] of the drone in the
  world; ``R_wb`` the body-to-world rotation (body x forward, z up);
* ``step(x_vd_m_s)`` takes the commanded world velocity [m/s];
* ``render()`` returns ``"rgb"`` (H, W, 3) uint8, ``"depth"`` (H, W) float32
  planar depth [m] (distance to the image plane; 0 where nothing is seen) and
  ``"labels"`` (H, W) int32 constraint-group ids (``-1`` = none, e.g. the
  ground or the sky).  Implementations may add keys (e.g. ``"instances"``).

A bus node wraps an implementation as a driver: it calls :meth:`DroneSim.step`
at ``1 / dt`` Hz with the latest command, publishes the state, and publishes
the constraint rows and camera frames at the camera's rate.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from lfh_casadi.constraints.rows import ConstraintSet


@dataclass(frozen=True, eq=False)   # array fields: identity equality
class SimState:
    """The drone's state after a reset or a step.

    Attributes
    ----------
    t
        Simulated time [s] since the reset.
    x_p
        (3,) position in the world [m].
    x_v
        (3,) velocity in the world [m/s].
    R_wb
        (3, 3) body-to-world rotation (body x forward, y left, z up).
    """

    t: float
    x_p: np.ndarray
    x_v: np.ndarray
    R_wb: np.ndarray


@runtime_checkable
class DroneSim(Protocol):
    """A simulated drone in a world of labelled obstacles (see the module docstring)."""

    #: step length [s]
    dt: float

    def reset(self, seed: int) -> SimState:
        """Put the drone at the world's start (seeded) and return its state."""
        ...

    def step(self, x_vd_m_s: np.ndarray) -> SimState:
        """Advance one step of ``dt`` with the commanded velocity (3,) [m/s]."""
        ...

    def constraints(self) -> ConstraintSet:
        """Return the safety representation's constraint rows at the current state."""
        ...

    def render(self) -> dict[str, np.ndarray]:
        """Camera images at the current state: ``rgb``, ``depth`` [m], ``labels``."""
        ...
