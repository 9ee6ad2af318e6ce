"""Tests of flight_server: sync, estimator, control, core, shell and client, in process."""
