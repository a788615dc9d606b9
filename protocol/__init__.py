"""MAVLink codec, UDP transports and the link emulator."""
