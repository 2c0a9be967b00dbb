"""The test MAVLink vehicle on one host, for the multi-host tests.

``python -m tests.hosts.mavpeer ADDRESS NORTH,EAST,DOWN [TAU_S]`` runs
:class:`tests.support.peers.mavlink_vehicle.MavlinkVehicle` (PX4, armed in
OFFBOARD, so it follows the setpoints it receives) on the pymavlink
connection ADDRESS (``udpout:127.0.0.1:14540``: the driver on the same host
listens there), starting at the given local NED position [m], its velocity following the
setpoints with the lag TAU_S [s] (0.05 by default; a long one keeps it where
it started, a heavy vehicle). It prints
``ready``, runs until stdin closes, then prints one JSON object:
``setpoints``, ``[t, vn, ve, vd]`` of every ``SET_POSITION_TARGET_LOCAL_NED``
(t on the wall clock [s], velocity NED [m/s]), and ``trajectory``, every
10th ``[t, north, east, down]``.
"""

from __future__ import annotations

import json
import sys
import time


def main(argv: list[str]) -> int:
    """Run the vehicle (see the module docstring)."""
    from tests.support.peers.mavlink_vehicle import MavlinkVehicle

    pos = tuple(float(c) for c in argv[1].split(","))
    tau_s = float(argv[2]) if len(argv) > 2 else 0.05
    vehicle = MavlinkVehicle(argv[0], autopilot="px4", armed=True, mode="OFFBOARD",
                             rate_hz=50.0, tau_s=tau_s, pos_ned_m=pos)
    vehicle.start()
    print("ready", flush=True)
    try:
        sys.stdin.read()
    finally:
        vehicle.stop()
    wall = time.time() - time.monotonic()   # the peer stamps with time.monotonic()
    out = {"setpoints": [[s.t + wall, *s.vel_ned_m_s] for s in vehicle.setpoints],
           "trajectory": [[t + wall, n, e, d] for t, n, e, d in vehicle.trajectory[::10]]}
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
