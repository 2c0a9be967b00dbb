"""State estimation from measurements of the drone (no I/O).

:mod:`~lfh_casadi.estimation.mocap` turns motion-capture positions into
position and velocity: a constant-velocity Kalman filter with latency
compensation, outlier gating and tracking-loss detection;
:mod:`~lfh_casadi.estimation.attitude` turns their orientations into the body
angular velocity.
"""

from lfh_casadi.estimation.attitude import AngularRateEstimator, AngularRateSettings
from lfh_casadi.estimation.mocap import Estimate, MocapFilter, MocapFilterSettings, Update

__all__ = ["AngularRateEstimator", "AngularRateSettings", "Estimate", "MocapFilter",
           "MocapFilterSettings", "Update"]
