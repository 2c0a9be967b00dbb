"""The haptic loop's math: stylus -> ``x_vd`` -> ``u_ref`` -> CBF-QP -> force.

Pure computation and the state it carries from one tick to the next; no
bus, no threads, no clock reads (time comes in as arguments), no logging:

* :mod:`lfh_casadi.loop.stylus`: a stylus position [mm, device frame]
  becomes ``x_vd`` [m/s, world] (neutral point, dead band, axis map, scale,
  speed limit) and a world force goes back to the device frame;
* :mod:`lfh_casadi.loop.gains`: the per-group gains table (hot reload,
  default gains for groups it does not know);
* :mod:`lfh_casadi.loop.law`: the law's settings (:class:`~lfh_casadi.loop.law.LawSettings`)
  and the row cut's rule (:func:`~lfh_casadi.loop.law.closest_rows`);
* :mod:`lfh_casadi.loop.servo`: the tick itself, in C (``lfh_servo.h``,
  shipped with the generated solver): stylus mapping, ``u_ref``, rows
  propagated to the tick, the ``m_max`` cut, ramped per-group gains, the
  CBF-QP, ``|F| <= f_max``, the stale-input ramp, the status bits, with
  lock-free inputs and a ring of per-tick records; the ctypes wrapper
  configures, feeds, ticks and drains it.

One law for every caller: the device's servo thread
(:mod:`drivers.devices.servo_device`), the servo loop in the device process
(:class:`bridge.nodes.servo_loop.ServoLoop`), the remote loop
(:class:`bridge.nodes.haptic.HapticLoop`, one ``Servo.tick`` per ``cmd_vel``)
and the scripted stylus all tick the same C code.
"""
