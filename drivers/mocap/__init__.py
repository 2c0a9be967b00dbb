"""Motion capture: OptiTrack NatNet and its bus node."""
