"""Tests of plant_emulator: its core in lockstep, its physical layers, scenarios, faults."""
