"""The formation service: flies a fleet of MAVLink vehicles with the consensus law."""
