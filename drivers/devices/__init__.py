"""Haptic and input devices: Geomagic Touch (OpenHaptics), keyboard; the device node."""
