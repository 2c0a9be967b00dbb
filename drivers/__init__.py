"""Hardware and simulators on the bus, above :mod:`bridge` and the core.

``vehicles/`` (one :class:`~drivers.vehicles.base.Vehicle` interface: mock,
Tello, MAVLink, AirSim, and the generic vehicle node), ``devices/`` (Touch,
keyboard), ``mocap/`` (NatNet), ``sim/`` (MuJoCo and analytic simulators);
:mod:`drivers.registry` is the table ``lfh run NAME`` starts from.
"""
