"""Audio I/O: one backend protocol, a sounddevice (PortAudio) backend and the loopback plant."""
