"""Tests of protocol: codecs, artifacts, the flight log."""
