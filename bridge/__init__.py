"""Zenoh bus: key expressions, message types and nodes."""
