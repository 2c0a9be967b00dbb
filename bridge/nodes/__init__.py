"""Bus nodes: each one object owning its Zenoh session, subscribers and thread.

Modules
-------
base
    :class:`~bridge.nodes.base.Node` (lifecycle, status, guarded callbacks).
haptic
    The haptic loop (CBF-QP per ``cmd_vel``, watchdogs, gains hot reload).
recorder
    Every ``lfh/<robot>/**`` payload into a rosbag2 folder with MCAP storage.
stylus
    The scripted operator's stylus as a device node.
queued
    A publisher that sends from its own thread (the loop's samples).
serve
    Run a node until Ctrl-C / SIGTERM (``lfh run``).
foxglove
    The live view: the rig over the Foxglove WebSocket protocol (``lfh run foxglove``).
foxglove_scene
    The Foxglove scene of bus messages (shared with the recording converter).
foxglove_layout
    The Foxglove layout file of the live view.

The simulator node is :mod:`drivers.sim.node`; rig files are
:mod:`lfh_casadi.cli.rig`.

Start a node with ``with Node(...) as node:``; ``lfh run NODE`` does the same
from the command line. The math stays in :mod:`lfh_casadi` (the control law in
:mod:`lfh_casadi.loop`); nodes decode, call it and encode.
"""
