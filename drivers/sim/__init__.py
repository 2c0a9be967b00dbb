"""Simulated drone: a MuJoCo world of labelled obstacles, an FPV camera, two safety sources.

* :mod:`drivers.sim.base`: the interface (:class:`~drivers.sim.base.DroneSim`,
  :class:`~drivers.sim.base.SimState`);
* :mod:`drivers.sim.world`: the typed world description (obstacles with a
  name, a group, a primitive and a pose) and the MuJoCo XML it builds;
* :mod:`drivers.sim.mujoco_sim`: the MuJoCo implementation (needs the ``sim``
  extra and EGL; see :mod:`drivers.sim.render`);
* :mod:`drivers.sim.synthetic`: the analytic implementation (fast, no camera);
* :mod:`drivers.sim.node`: the simulator as a bus node (state, rows, images);
* :mod:`drivers.sim.vehicle`: any simulator behind the vehicle interface
  (:mod:`drivers.vehicles.base`), for the generic vehicle node.
"""
