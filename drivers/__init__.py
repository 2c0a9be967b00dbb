"""Device, drone, motion-capture and simulator drivers (bus nodes)."""
