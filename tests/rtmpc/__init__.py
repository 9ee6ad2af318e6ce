"""Tests of rtmpc: references, the expert NMPC, the tube, imitation, evaluation."""
