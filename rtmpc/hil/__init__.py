"""Hardware-in-the-loop flights: the real flight server against the plant emulator on loopback.

`hil run` flies one experiment (N repeats), `hil sweep` the paper's experiments, and
`rtmpc.hil.results` writes docs/RESULTS.md from their metrics. Nothing here imports torch or
casadi: a HIL run needs only the two processes, their logs and matplotlib for the plots.
"""
