"""Force allocation between [F, tau_x, tau_y] and the four unit forces f_1..f_4 (Supplement).

Standard map A = [[1, 1, 1, 1], [-l_x, l_x, l_x, -l_x], [-l_y, -l_y, l_y, l_y]]. A lift f_i
along body z at body position (x_i, y_i) gives tau = (y_i f_i, -x_i f_i), so l_x is the
distance from the body x-axis (|y_i|) and l_y the distance from the body y-axis (|x_i|), and
the modules sit at (x, y) = 1: (+l_y, -l_x), 2: (+l_y, +l_x), 3: (-l_y, +l_x), 4: (-l_y, -l_x),
counter-clockwise seen from above, starting front-right. See docs/conventions.md.
"""

from __future__ import annotations

import numpy as np

A_PRIME = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])


def standard_map(arm_x: float, arm_y: float) -> np.ndarray:
    """The 3x4 matrix A with [F, tau_x, tau_y] = A f."""
    return np.array(
        [
            [1.0, 1.0, 1.0, 1.0],
            [-arm_x, arm_x, arm_x, -arm_x],
            [-arm_y, -arm_y, arm_y, arm_y],
        ]
    )


def forces_to_wrench(f: np.ndarray, arm_x: float, arm_y: float) -> np.ndarray:
    """[F, tau_x, tau_y] (N, N m) from unit forces f (..., 4) in N."""
    f = np.asarray(f, dtype=float)
    return np.stack(
        (
            f[..., 0] + f[..., 1] + f[..., 2] + f[..., 3],
            arm_x * (-f[..., 0] + f[..., 1] + f[..., 2] - f[..., 3]),
            arm_y * (-f[..., 0] - f[..., 1] + f[..., 2] + f[..., 3]),
        ),
        axis=-1,
    )


def allocate_unit_forces(
    u: np.ndarray,
    arm_x: float,
    arm_y: float,
    tau_ext: np.ndarray | None = None,
) -> np.ndarray:
    """Non-negative unit forces (..., 4) in N for u = [F, tau_x, tau_y] (..., 3).

    Supplement: u' = 1/4 [(tau_x - tau_ext_x)/l_x, (tau_y - tau_ext_y)/l_y], delta = A' u',
    f_ini = F/4. The commanded torques (minus the estimated external torque) are produced
    exactly; the collective share is raised just enough that no unit force is negative,
    f_ini' = max(f_ini, -min_i delta_i), f_i = f_ini' + delta_i. (The printed formula
    max(f_ini + min delta, 0) would lower the thrust by |min delta| even when no force is
    negative, contradicting its stated intent; this is the intended reading.)
    A negative F is treated as zero collective thrust.
    """
    u = np.asarray(u, dtype=float)
    tx = u[..., 1]
    ty = u[..., 2]
    if tau_ext is not None:
        te = np.asarray(tau_ext, dtype=float)
        tx = tx - te[..., 0]
        ty = ty - te[..., 1]
    ux = 0.25 * tx / arm_x
    uy = 0.25 * ty / arm_y
    delta = np.stack((-ux - uy, ux - uy, ux + uy, -ux + uy), axis=-1)
    f_ini = np.maximum(0.25 * u[..., 0], 0.0)
    f_ini = np.maximum(f_ini, -np.min(delta, axis=-1))
    return f_ini[..., None] + delta
