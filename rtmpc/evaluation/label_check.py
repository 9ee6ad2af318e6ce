"""How far the tangential predictor is from the NMPC it linearises, against the perturbation.

    rtmpc label-check DEMO_DIR TUBE_DIR [--steps N] [--scales 0.1 0.3 1] [--bin 0.5]

One state per demonstration step is drawn in the tube (rtmpc.augment.sample_tube_states, seed
0) and scaled towards the demonstration's state by each factor s; the NMPC is solved at those
states in order (rtmpc.dagger.relabel, warm starts chained along them) and compared with the
label the augmentation gives the same state, clip(u_mpc + K (x - x_mpc), U_mpc). Printed per
time bin: the RMS of NMPC - label ("error") and of NMPC - u_mpc (the feedback itself), in the
scaled input [F / m g, tau_x / (m g l_x), tau_y / (m g l_y)]. An error that grows as s^2 says K
is the NMPC's derivative and the NMPC is curved; one that grows as s says K is wrong.
DEMO_DIR: runs/expert-NAME-<hash>-s<seed>/ (demo.npz); TUBE_DIR: runs/tube-NAME-<hash>-s<seed>/.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np

from protocol import ReferenceArtifact
from rtmpc.evaluation.ancillary import AncillaryController
from rtmpc.imitation import relabel, sample_tube_states


def compare(nmpc: Any, ref: ReferenceArtifact, t: np.ndarray, x_mpc: np.ndarray,
            u_mpc: np.ndarray, K: np.ndarray, dx: np.ndarray, scales: list[float],
            u_set: tuple[np.ndarray, np.ndarray], u_scale: np.ndarray,
            seed: int = 0) -> dict[float, dict[str, np.ndarray]]:
    """Per scale s: {"error": NMPC - label (T, 3), "feedback": NMPC - u_mpc (T, 3), "ok" (T,)}
    in scaled input units, at x_mpc + s (x_draw - x_mpc) (quaternion renormalised); t (T,),
    x_mpc (T, 13), u_mpc (T, 3), K (T, 3, 13) (NaN rows: no feedback), dx (13,)."""

    law = AncillaryController(t, x_mpc, u_mpc, K, u_set, u_scale)  # the label of a state
    draw = sample_tube_states(x_mpc, dx, 1, np.random.default_rng(seed))[:, 0, :] - x_mpc
    out: dict[float, dict[str, np.ndarray]] = {}
    for s in scales:
        x = x_mpc + s * draw
        x[:, 6:10] /= np.linalg.norm(x[:, 6:10], axis=1, keepdims=True)
        lab = relabel(nmpc, ref, t, x)
        label = np.array([law(xk[0:3], xk[3:6], xk[6:10], xk[10:13], float(tk))
                          for tk, xk in zip(t, x, strict=True)])
        out[s] = {"error": (lab.u - label) / u_scale, "feedback": (lab.u - u_mpc) / u_scale,
                  "ok": lab.ok}
    return out


def rms_by_bin(t: np.ndarray, e: np.ndarray, width: float) -> list[tuple[float, float,
                                                                         np.ndarray]]:
    """[(t0, t1, RMS (3,))] of e (T, 3) over consecutive bins of `width` s of t (T,)."""
    edges = np.arange(t[0], t[-1] + width, width)
    rows = []
    for a, b in itertools.pairwise(edges):
        m = (t >= a) & (t < b)
        if m.any():
            rows.append((float(a), float(b), np.sqrt(np.mean(e[m] ** 2, axis=0))))
    return rows
