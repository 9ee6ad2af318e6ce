"""State layout x = [p, v, q, omega] (13) and input layout u = [F, tau_x, tau_y] (3).

p: m, world. v: m/s, world. q: unit quaternion [w, x, y, z], Hamilton, body-to-world.
omega: rad/s, body frame. F: N along body z. tau_x, tau_y: N m about body x, y.
"""

from __future__ import annotations

import numpy as np

NX = 13
NU = 3
P = slice(0, 3)
V = slice(3, 6)
Q = slice(6, 10)
W = slice(10, 13)

U_F = 0
U_TX = 1
U_TY = 2


def make_state(p=(0.0, 0.0, 0.0), v=(0.0, 0.0, 0.0), q=(1.0, 0.0, 0.0, 0.0),
               omega=(0.0, 0.0, 0.0)) -> np.ndarray:
    """One state vector (13,) from its parts."""
    x = np.zeros(NX)
    x[P] = p
    x[V] = v
    x[Q] = q
    x[W] = omega
    return x


def hover_input(weight: float) -> np.ndarray:
    """u = [m g, 0, 0]."""
    return np.array([weight, 0.0, 0.0])
