"""The robot in numbers: parameters, state layout, dynamics, attitude math, allocation, f2v maps.

No I/O beyond reading configuration files, no clock.
"""
