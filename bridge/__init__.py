"""Zenoh bus: key expressions, message types and nodes.

Modules
-------
keys
    Key expressions ``lfh/<robot>/...``, their ROS 2 types and rates.
messages
    Typed messages and their CDR encoding (rosbags; :mod:`bridge.cdr` for
    the 1 kHz types); the types are defined in ``msg_standard`` and
    ``msg_lfh``, their shared checks in ``msg_base``.
decoding
    The dropping/counting :class:`~bridge.decoding.Decoder` for the bus edge.
config
    Session configuration (peer on loopback, multicast scouting off) and
    :func:`~bridge.config.open_session`.

Importing the package imports neither zenoh nor rosbags; import the modules.
"""
