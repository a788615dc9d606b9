"""Simulated vehicles: the paper's autopilot model and (SITL) MAVLink autopilots."""
