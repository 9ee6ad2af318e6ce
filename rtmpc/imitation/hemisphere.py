"""The quaternion sequence a policy artifact carries for the network's quaternion sign.

The network sees the four numbers of q_nn, put in the hemisphere of the artifact's x_mpc
quaternion at the same time (flight_server.alignment.same_hemisphere, in training and in the
server). The expert's quaternion path is continuous, so each full rotation (a flip) ends on
-q: between the ten flips the robot hovers alternately at q = +1 and -1, and the network has to
learn every physical state twice, told apart by trajectory time only.

`canonical_hemispheres` gives a sequence of the same rotations with the sign chosen per sample:
w >= 0 wherever |w| >= `hysteresis`, the previous sample's sign in between. Every flip then
starts and ends at w = +1 and jumps sign once in the same place, shortly after the body passes
upside down (w < -hysteresis); identical flips have identical network inputs. The jump is a
sign flip of the reference only; the hemisphere test is a dot product with it, so states near
the jump are put on one side or the other without ambiguity.
"""

from __future__ import annotations

import numpy as np


def canonical_hemispheres(q: np.ndarray, hysteresis: float = 0.1) -> np.ndarray:
    """Quaternions q (T, 4) [w, x, y, z], each multiplied by +1 or -1 as the module says.
    The first sample gets w >= 0 (or +1 where |w| < hysteresis)."""
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != 4:
        raise ValueError(f"quaternions (T, 4) expected, got {q.shape}")
    if not 0.0 <= hysteresis < 1.0:
        raise ValueError(f"hysteresis must be in [0, 1), got {hysteresis}")
    s = np.empty(q.shape[0])
    sign = 1.0
    for k, w in enumerate(q[:, 0]):
        if abs(w) >= hysteresis:
            sign = 1.0 if w >= 0.0 else -1.0
        s[k] = sign
    return q * s[:, None]


def canonical_nominal(x: np.ndarray, hysteresis: float = 0.1) -> np.ndarray:
    """A copy of states x (T, 13) [p, v, q, omega] with canonical_hemispheres' quaternions."""
    out = np.array(x, dtype=float, copy=True)
    out[:, 6:10] = canonical_hemispheres(out[:, 6:10], hysteresis)
    return out
