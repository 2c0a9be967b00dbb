"""Vehicles: Tello (SDK over UDP), MAVLink 2, AirSim, each with its bus node."""
