"""State estimation from measurements of the drone (no I/O).

:mod:`~lfh_casadi.estimation.mocap` turns motion-capture positions into
position and velocity: a constant-velocity Kalman filter with latency
compensation, outlier gating and tracking-loss detection.
"""

from lfh_casadi.estimation.mocap import Estimate, MocapFilter, MocapFilterSettings, Update

__all__ = ["Estimate", "MocapFilter", "MocapFilterSettings", "Update"]
