"""Vehicles behind one interface, and the one bus node that drives any of them.

* :mod:`drivers.vehicles.base`: the interface (:class:`~drivers.vehicles.base.Vehicle`,
  :class:`~drivers.vehicles.base.VehicleState`);
* :mod:`drivers.vehicles.node`: the generic vehicle node (command timeout,
  status, failsafes) around any backend;
* :mod:`drivers.vehicles.mock`: the mock backend (tests, demos);
* one driver per vehicle, each a client (I/O), its wire format (no I/O) and
  its node module (settings, backend, flags): Tello (``tello``,
  ``tello_wire``, ``tello_node``), MAVLink 2 (``mavlink``, ``mavlink_wire``,
  ``mavlink_node``), AirSim (``airsim``, ``msgpack_rpc``, ``airsim_node``).
"""
