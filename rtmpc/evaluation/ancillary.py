"""The tangential predictor flown as a controller: u = clip(u_mpc(t) + K(t) (x - x_mpc(t)), U_mpc).

Every augmented label of one demonstration (rtmpc.augment) is this law at a sampled state; here
it is a feedback law of the estimate in the policy's slot of the lockstep core, so a policy
that fitted its labels exactly would fly like this. Comparing the two tells whether a policy is
limited by its fit or by its labels. `rtmpc eval POLICY --ancillary DEMO_DIR` flies it with the
policy's tube monitor (DEMO_DIR: the expert demonstration the policy was trained from,
runs/expert-NAME-<hash>-s<seed>/).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from hil import evaluate_policy
from protocol import PolicyArtifact, ReferenceArtifact
from robot_model import load_robot_params
from rtmpc.expert import input_scale
from rtmpc.imitation import project_polytope
from rtmpc.problem import default_sets


class AncillaryController:
    """u (3,) = [F, tau_x, tau_y] (N, N m, body) from the estimate at trajectory time t (s).

    t (T,), x_mpc (T, 13), u_mpc (T, 3), K (T, 3, 13) of one demonstration (NaN rows of K: no
    feedback at that step, u_mpc alone); u_set (G, h) and u_scale (3,) as rtmpc.augment. The
    step is the nearest one to t (clamped at the ends); q is put in x_mpc's hemisphere.
    """

    def __init__(self, t: np.ndarray, x_mpc: np.ndarray, u_mpc: np.ndarray, K: np.ndarray,
                 u_set: tuple[np.ndarray, np.ndarray], u_scale: np.ndarray) -> None:
        self.t0 = float(t[0])
        self.dt = float(t[1] - t[0]) if t.size > 1 else 1.0
        self.x_mpc = np.asarray(x_mpc, dtype=float)
        self.u_mpc = np.asarray(u_mpc, dtype=float)
        K = np.array(K, dtype=float)
        self.feedback = np.all(np.isfinite(K.reshape(K.shape[0], -1)), axis=1)
        K[~self.feedback] = 0.0
        self.K = K
        self.G, self.h = u_set
        self.u_scale = np.asarray(u_scale, dtype=float)
        self.omega_nn = np.zeros(3)

    def __call__(self, p: np.ndarray, v: np.ndarray, q: np.ndarray, omega: np.ndarray,
                 t: float, out: np.ndarray | None = None) -> np.ndarray:
        self.omega_nn[:] = omega
        k = int(np.clip(round((t - self.t0) / self.dt), 0, self.x_mpc.shape[0] - 1))
        xm = self.x_mpc[k]
        qn = np.asarray(q, dtype=float) / np.linalg.norm(q)
        if float(np.dot(qn, xm[6:10])) < 0.0:
            qn = -qn
        x = np.concatenate((p, v, qn, omega))
        u = self.u_mpc[k] + self.K[k] @ (x - xm)
        u = project_polytope(u[None, :], self.G, self.h, self.u_scale)[0]
        if out is None:
            out = np.empty(3)
        out[:] = u
        return out


def load_ancillary(demo_dir: str | Path) -> AncillaryController:
    """The controller of the demonstration in `demo_dir` (its demo.npz), with the default
    actuator polytope and input scale of configs/robot.toml."""
    f = Path(demo_dir) / "demo.npz"
    if not f.exists():
        raise FileNotFoundError(f"{f} not found (an expert demonstration folder, "
                                "runs/expert-NAME-<hash>-s<seed>/)")
    params = load_robot_params()
    sets = default_sets(params)
    with np.load(f) as z:
        return AncillaryController(z["t"], z["x_mpc"], z["u_mpc"], z["K"],
                                   (sets.u_mpc.G, sets.u_mpc.h), input_scale(params))


def evaluate_ancillary(ref: ReferenceArtifact, policy: PolicyArtifact, demo_dir: str | Path, *,
                       scenario: str = "nominal", seeds: list[int], tube: bool = True,
                       progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """metrics.json contents of the tangential predictor of `demo_dir` flown in the slot of
    `policy` (its tube monitor on unless `tube` is False) over `seeds`."""
    ctl = load_ancillary(demo_dir)
    out = evaluate_policy(ref, policy, scenario=scenario, seeds=seeds, tube=tube,
                          progress=progress, controller=lambda _c: ctl, label="ancillary")
    out["demonstration"] = str(demo_dir)
    return out
