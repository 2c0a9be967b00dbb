"""Motion capture: OptiTrack NatNet (client, wire format) and its bus node."""
