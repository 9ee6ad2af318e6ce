"""The actuator input set: which u = [F, tau_x, tau_y] the four modules can produce.

With unit forces f_i = F/4 + delta_i(tau) (the allocation of `robot_model.allocation`, no
collective raise), 0 <= f_i <= f_max_i is a polytope G u <= h of 8 half-spaces. This is the
exact set of wrenches the modules can produce without raising the collective, and is what the
MPC uses as U_mpc (with f_max scaled by a margin) and the reference generator as U_ref.
"""

from __future__ import annotations

import numpy as np

# delta_i = sx_i * tau_x / (4 l_x) + sy_i * tau_y / (4 l_y)  (rows of A')
MODULE_SIGNS = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])


def unit_force_matrix(arm_x: float, arm_y: float) -> np.ndarray:
    """M (4, 3) with f = M u for the plain allocation f_i = F/4 + delta_i."""
    m = np.empty((4, 3))
    m[:, 0] = 0.25
    m[:, 1] = MODULE_SIGNS[:, 0] / (4.0 * arm_x)
    m[:, 2] = MODULE_SIGNS[:, 1] / (4.0 * arm_y)
    return m


def input_polytope(arm_x: float, arm_y: float, f_max: np.ndarray,
                   f_min: float | np.ndarray = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(G (8, 3), h (8,)) with G u <= h  <=>  f_min <= M u <= f_max (N)."""
    m = unit_force_matrix(arm_x, arm_y)
    fmax = np.broadcast_to(np.asarray(f_max, dtype=float), (4,))
    fmin = np.broadcast_to(np.asarray(f_min, dtype=float), (4,))
    return np.vstack((m, -m)), np.concatenate((fmax, -fmin))


def torque_limits_at(thrust: float, arm_x: float, arm_y: float,
                     f_max: np.ndarray) -> tuple[float, float]:
    """Largest |tau_x| (with tau_y = 0) and |tau_y| (with tau_x = 0) at a given thrust (N m)."""
    f0 = 0.25 * thrust
    room = float(min(f0, float(np.min(f_max)) - f0))
    room = max(room, 0.0)
    # a pure tau_x puts +-tau_x/(4 l_x) on every module
    return 4.0 * arm_x * room, 4.0 * arm_y * room
