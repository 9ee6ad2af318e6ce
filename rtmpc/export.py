"""Policy export: the artifact the flight server loads (protocol.artifacts.PolicyArtifact).

Weights and normalisation from rtmpc.bc; the expert's nominal trajectory (t, x_mpc, u_mpc on
the 0.005 s grid); the tube centre x'_mpc and half-widths dx' for the tube monitor; r1_mpc,
the body x-axis of x_mpc, for frame alignment (dx' grown by the estimation error, see
ESTIMATE_MARGIN); provenance (config hash, seed, package
versions, expert solves spent).
"""

from __future__ import annotations

import platform
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from protocol.artifacts import PolicyArtifact, save_policy
from rtmpc.augment import body_x_axes
from rtmpc.bc import Weights
from rtmpc.tube import to_tube_coordinates

DXP_FLOOR = np.array([1e-3] * 3 + [1e-2] * 3 + [1e-2] * 3 + [0.1] * 3)
"""Smallest tube half-width per x' component (1 mm, 1 cm/s, 0.6 deg, 6 deg/s): a component
the Monte-Carlo tube saw (nearly) constant must not make the monitor fire on estimator noise
(assumed: the UKF's errors are of this order, flight_server.estimator)."""


ESTIMATE_MARGIN = np.array([1e-3] * 3 + [0.03] * 3 + [0.025] * 3 + [1.5, 2.5, 0.8])
"""Added to the Monte-Carlo half-widths dx' in the artifact: the monitor checks the UKF's
estimate, not the true state, so its tube is the true-state tube grown by the estimation error
(per-sample 99th percentile of |x'_est - x'_true| over lockstep saccade flights, nominal
scenario, rounded up: 0.3-0.4 mm, 2 cm/s, 1 deg, 1.0 / 2.0 / 0.5 rad/s; rates are the UKF's
least observed states). Without it a rate component of a few tenths of a rad/s (yaw on an
xz-plane trajectory) fires the fallback on estimator noise alone."""


def monitor_half_widths(dxp: np.ndarray) -> np.ndarray:
    """dx' of the artifact: Monte-Carlo dx' (12,) + ESTIMATE_MARGIN, at least DXP_FLOOR."""
    return np.maximum(np.asarray(dxp, dtype=float) + ESTIMATE_MARGIN, DXP_FLOOR)


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("numpy", "torch", "casadi", "scipy"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "absent"
    return out


def build_artifact(name: str, weights: Weights, dt: float, x_mpc: np.ndarray,
                   u_mpc: np.ndarray, dxp: np.ndarray,
                   provenance: dict[str, Any]) -> PolicyArtifact:
    """The artifact of a policy trained along the nominal x_mpc (T, 13), u_mpc (T, 3)."""
    T = x_mpc.shape[0]
    x = x_mpc.copy()
    x[:, 6:10] /= np.linalg.norm(x[:, 6:10], axis=1, keepdims=True)
    r1 = body_x_axes(x[:, 6:10])
    r1 /= np.linalg.norm(r1, axis=1, keepdims=True)
    n = weights.norm
    prov = {"versions": package_versions(), **provenance}
    return PolicyArtifact(
        name=name, hidden=weights.hidden, activation=weights.activation,
        weights=tuple(np.asarray(w, dtype=float) for w in weights.layers),
        in_mean=n.in_mean.astype(float), in_std=n.in_std.astype(float),
        out_mean=n.out_mean.astype(float), out_std=n.out_std.astype(float), dt=dt,
        t=dt * np.arange(T), x_mpc=x, u_mpc=u_mpc.astype(float),
        xp_mpc=to_tube_coordinates(x, x), dxp=monitor_half_widths(dxp),
        r1_mpc=r1, provenance=prov)


def export_policy(path: str | Path, art: PolicyArtifact) -> Path:
    p = Path(path)
    save_policy(p, art)
    return p
