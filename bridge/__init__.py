"""Zenoh bus: key expressions, message types and nodes.

Modules
-------
keys
    Key expressions ``lfh/<robot>/...``, their ROS 2 types and rates.
messages
    Typed messages, CDR encoding (rosbags) and the dropping/counting
    :class:`~bridge.messages.Decoder`.
config
    Session configuration (peer on loopback, multicast scouting off) and
    :func:`~bridge.config.open_session`.

Importing the package imports neither zenoh nor rosbags; import the modules.
"""
