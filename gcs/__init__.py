"""Formation service, control law and offline simulator for multi-UAV consensus formation flight."""
