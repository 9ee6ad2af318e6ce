"""The test suite: one folder per package, tests/system for the real processes."""
