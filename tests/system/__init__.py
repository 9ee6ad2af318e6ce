"""Tests that start the real processes (flight-server, plant-emulator) on loopback."""
