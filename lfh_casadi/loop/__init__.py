"""The haptic loop's math: stylus -> ``x_vd`` -> ``u_ref`` -> CBF-QP -> force.

Pure computation and the state it carries from one tick to the next; no
bus, no threads, no clock reads (time comes in as arguments), no logging:

* :mod:`lfh_casadi.loop.stylus`: a stylus position [mm, device frame]
  becomes ``x_vd`` [m/s, world] (neutral point, dead band, axis map, scale,
  speed limit) and a world force goes back to the device frame;
* :mod:`lfh_casadi.loop.gains`: the per-group gains table (hot reload,
  default gains for groups it does not know);
* :mod:`lfh_casadi.loop.law`: the force law of one tick (row cut to
  ``m_max``, per-row gains, the generated solver, the ``|F| <= f_max`` guard,
  the stale-input ramp, the status bits);
* :mod:`lfh_casadi.loop.servo`: the same tick in C (``lfh_servo.h``, shipped
  with the generated solver) for a device's servo thread, with rows
  propagated to the tick, lock-free inputs and a ring of per-tick records;
  the ctypes wrapper configures, feeds, ticks and drains it (the bus node
  does not use it yet).

The bus node :class:`bridge.nodes.haptic.HapticLoop` and the device driver
:mod:`drivers.devices.node` are thin shells around these.
"""
