"""Tests of robot_model: parameters, attitude math, dynamics, allocation, actuator maps."""
