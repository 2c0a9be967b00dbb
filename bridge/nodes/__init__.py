"""Bus nodes: each one object owning its Zenoh session, subscribers and thread.

Modules
-------
base
    :class:`~bridge.nodes.base.Node` (lifecycle, status, guarded callbacks).
haptic
    The haptic loop (CBF-QP per ``cmd_vel``, watchdogs, gains hot reload).
recorder
    Every ``lfh/<robot>/**`` payload into a rosbag2 folder with MCAP storage.
sim_node
    A simulator with the DroneSim interface on the bus.
synthetic_sim
    The fast analytic simulator (tests, the bundled simulated rig).
stylus
    The scripted operator's stylus as a device node.
rig
    Rig files (``lfh up RIG.toml``).

Start a node with ``with Node(...) as node:``; ``lfh run NODE`` does the same
from the command line. The math stays in :mod:`lfh_casadi`; nodes decode,
call it and encode.
"""
