"""Real-time OS primitives shared by the flight server and the plant emulator shells."""
