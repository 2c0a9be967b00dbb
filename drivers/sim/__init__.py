"""Simulated drone: a MuJoCo world of labelled obstacles, an FPV camera, two safety sources.

* :mod:`drivers.sim.base`: the interface (:class:`~drivers.sim.base.DroneSim`,
  :class:`~drivers.sim.base.SimState`);
* :mod:`drivers.sim.world`: the typed world description (obstacles with a
  name, a group, a primitive and a pose) and the MuJoCo XML it builds;
* :mod:`drivers.sim.mujoco_sim`: the MuJoCo implementation (needs the ``sim``
  extra and EGL; see :mod:`drivers.sim.render`).
"""
