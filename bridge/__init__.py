"""Zenoh bus: key expressions, message types and nodes.

Modules
-------
keys
    Key expressions ``lfh/<robot>/...``, their ROS 2 types and rates.
messages
    Typed messages and their CDR encoding (rosbags; :mod:`bridge.cdr` for
    the 1 kHz types); the types are defined in ``messages.standard`` and
    ``messages.lfh``, their shared checks in ``messages.base``.
decoding
    The dropping/counting :class:`~bridge.decoding.Decoder` for the bus edge.
config
    Session configuration (peer on loopback, multicast scouting off) and
    :func:`~bridge.config.open_session`.
recording
    rosbag2/MCAP recordings: writer, tolerant reader, sessions, frames.
replay
    The editor's force replay onto the bus.
errors
    :class:`~bridge.errors.BusError`, the bus's error root.
nodes
    The bus nodes (haptic loop, recorder, scripted stylus).

Importing the package imports neither zenoh nor rosbags; import the modules.
"""
