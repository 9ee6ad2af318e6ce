"""Tests of hil: lockstep flights of both cores, results, held-out seeds."""
