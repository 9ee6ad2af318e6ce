"""Policy export: the artifact the flight server loads (protocol.artifacts.PolicyArtifact).

Weights and normalisation from rtmpc.bc; the expert's nominal trajectory (t, x_mpc, u_mpc on
the 0.005 s grid); the tube centre x'_mpc and half-widths dx' for the tube monitor; r1_mpc,
the body x-axis of x_mpc, for frame alignment (dx' grown by the estimation error and the
loop lag the Monte-Carlo tube does not model: ESTIMATE_MARGIN, LAG); provenance (config
hash, seed, package versions, expert solves spent).
"""

from __future__ import annotations

import platform
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from protocol import PhaseMap, PolicyArtifact, residual_table, save_policy
from rtmpc.expert import to_tube_coordinates
from rtmpc.imitation import Weights, body_x_axes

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


LAG = 0.020
"""s: the loop lag the Monte-Carlo tube does not see. The tube's rollouts fly the model plant,
where u acts at once on the true state; on the rig (and in the emulator) the robot acts on a
pose ~3 ms old, through a DAC that waits for the next cycle (~1.5 ms on average), a 2.5 ms
actuator delay and a 100 Hz actuator filter (~2.3 ms group delay): ~9 ms before the feedback
itself. Measured: the UKF's body rates of lockstep policy flights (nominal scenario, tube
monitor off, seeds 0-2) match x_mpc's best when x_mpc is delayed by 13-17 ms on the saccade
and 11-23 ms on the flip. A flight that lags the nominal by LAG stays within
max_t |x'_mpc(t) - x'_mpc(t - LAG)| of it, so that envelope is added to the monitor's tube."""


def lag_margin(xp_mpc: np.ndarray, dt: float, lag: float = LAG) -> np.ndarray:
    """max over t of |x'_mpc(t) - x'_mpc(t - lag)| per component (12,), xp_mpc (T, 12)."""
    k = max(1, round(lag / dt))
    if xp_mpc.shape[0] <= k:
        return np.zeros(xp_mpc.shape[1])
    return np.max(np.abs(xp_mpc[k:] - xp_mpc[:-k]), axis=0)


def monitor_half_widths(dxp: np.ndarray, xp_mpc: np.ndarray | None = None,
                        dt: float = 0.005, envelope: np.ndarray | None = None,
                        excursions: np.ndarray | None = None) -> np.ndarray:
    """dx' of the artifact: Monte-Carlo dx' (12,) + ESTIMATE_MARGIN (+ the lag envelope of
    xp_mpc (T, 12) when given), at least DXP_FLOOR and at least `envelope` (12,), the
    expert's own excursions on the emulator (expert_envelope). With the per-flight
    `excursions` (N, 12) behind that envelope, the whole is scaled by their
    envelope_scale."""
    base = base_half_widths(dxp, xp_mpc, dt)
    out = base if envelope is None else np.maximum(base, np.asarray(envelope, dtype=float))
    if excursions is not None:
        out = envelope_scale(excursions, base) * out
    return out


def base_half_widths(dxp: np.ndarray, xp_mpc: np.ndarray | None = None,
                     dt: float = 0.005) -> np.ndarray:
    """Monte-Carlo dx' (12,) + ESTIMATE_MARGIN (+ lag_margin of xp_mpc (T, 12) when given), at
    least DXP_FLOOR: the half-widths before the expert's own excursions on the emulator."""
    lagm = np.zeros(12) if xp_mpc is None else lag_margin(xp_mpc, dt)
    return np.maximum(np.asarray(dxp, dtype=float) + ESTIMATE_MARGIN + lagm, DXP_FLOOR)


def excursion_envelope(excursions: np.ndarray) -> np.ndarray:
    """The envelope (12,) of per-flight excursions (N, 12): the largest per component over
    the flights kept (rows of NaN: left out); zeros when none was kept."""
    e = np.asarray(excursions, dtype=float)
    kept = e[np.isfinite(e).all(axis=1)]
    return kept.max(axis=0) if kept.size else np.zeros(e.shape[1] if e.ndim == 2 else 12)


def envelope_scale(excursions: np.ndarray, base: np.ndarray) -> float:
    """The factor (>= 1) on the half-widths max(base, envelope) that makes them hold a rig the
    envelope's flights did not fly: a leave-one-flight-out (jackknife) conformal bound.

    Flight r's score is its largest excursion in the half-widths built without it,
    max_k e_rk / max(base_k, max_{r' != r} e_r'k); the factor is the largest score. If a new
    rig's expert flight is exchangeable with the N flown (draws of the same family), its
    score exceeds the largest of N with probability ~1 / (N + 1) (2 / (N + 1) at worst, the
    jackknife+ bound), so the monitor hands the expert itself over on that share of the
    family's rigs (~3-6 % with 35 flights). The envelope alone (factor 1) is exceeded in
    some component with probability up to 12 / (N + 1): each component's maximum is set by
    one flight, which a new rig exceeds by the spread of the top draws. excursions (N, 12),
    rows of NaN (flights left out) ignored; base (12,): base_half_widths. Fewer than two
    flights: 1."""
    scores = envelope_scores(excursions, base)
    return max(1.0, float(np.nanmax(scores[:, 0]))) if np.isfinite(scores).any() else 1.0


def envelope_scores(excursions: np.ndarray, base: np.ndarray) -> np.ndarray:
    """Each flight's leave-one-out score and the component that sets it, (N, 2): score
    max_k e_rk / max(base_k, max_{r' != r} e_r'k) and k; NaN for a flight left out (a row of
    NaN in `excursions` (N, 12)) and for every flight when fewer than two were kept."""
    e = np.asarray(excursions, dtype=float)
    b = np.asarray(base, dtype=float)
    out = np.full((e.shape[0], 2), np.nan)
    kept = np.flatnonzero(np.isfinite(e).all(axis=1))
    if kept.size < 2:
        return out
    for r in kept:
        others = e[kept[kept != r]].max(axis=0)
        ratio = e[r] / np.maximum(b, others)
        k = int(np.argmax(ratio))
        out[r] = ratio[k], k
    return out


def monitor_margins(dxp: np.ndarray, xp_mpc: np.ndarray, dt: float,
                    envelope: np.ndarray | None = None,
                    envelope_seeds: list[int] | None = None,
                    envelope_rigs: list[int | None] | None = None,
                    excursions: np.ndarray | None = None) -> dict[str, Any]:
    """The parts of dx' for the artifact's provenance (monitor_margins); envelope_rigs: the
    rig of each envelope flight (None: the rig as written), kept when any is a family's;
    excursions (N, 12): each envelope flight's (NaN: left out), kept with their
    envelope_scale."""
    out: dict[str, Any] = {
        "estimate": ESTIMATE_MARGIN.tolist(), "lag_s": LAG,
        "lag": lag_margin(xp_mpc, dt).tolist(), "monte_carlo": np.asarray(dxp).tolist()}
    if envelope is not None:
        out.update(expert_emulator=np.asarray(envelope).tolist(),
                   expert_seeds=list(envelope_seeds or []))
        if envelope_rigs is not None and any(r is not None for r in envelope_rigs):
            out["expert_rigs"] = list(envelope_rigs)
    if excursions is not None:
        e = np.asarray(excursions, dtype=float)
        out["expert_excursions"] = [None if not np.isfinite(row).all() else row.tolist()
                                    for row in e]
        out["envelope_scale"] = envelope_scale(e, base_half_widths(dxp, xp_mpc, dt))
    return out


def stored_excursions(margins: dict[str, Any]) -> np.ndarray | None:
    """The per-flight excursions (N, 12) a provenance's monitor_margins holds (NaN rows: the
    flights left out), None when it holds none (artifacts measured before they were kept)."""
    rows = margins.get("expert_excursions")
    if not isinstance(rows, list):
        return None
    return np.array([[np.nan] * 12 if r is None else r for r in rows], dtype=float)


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("numpy", "torch", "casadi", "scipy"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "absent"
    return out


def build_artifact(name: str, weights: Weights, dt: float, x_mpc: np.ndarray,
                   u_mpc: np.ndarray, dxp: np.ndarray, provenance: dict[str, Any],
                   envelope: np.ndarray | None = None,
                   envelope_seeds: list[int] | None = None,
                   phase: PhaseMap | None = None, aligned: bool = True,
                   k_mpc: np.ndarray | None = None,
                   envelope_rigs: list[int | None] | None = None,
                   excursions: np.ndarray | None = None) -> PolicyArtifact:
    """The artifact of a policy trained along the nominal x_mpc (T, 13), u_mpc (T, 3);
    envelope (12,): the expert's excursions on the emulator over `envelope_seeds`; phase:
    the time map of the network's input (None: trajectory time); aligned: the network's
    inputs are frame-aligned (False: body attitude and rates, protocol.artifacts); k_mpc
    (T, 3, 13): the expert's sensitivity an anchored network is taken about (meta.anchored;
    NaN stored as 0); envelope_rigs: the rig of each envelope flight (None: as written);
    excursions (N, 12): each envelope flight's, whose envelope_scale widens dx'."""
    T = x_mpc.shape[0]
    x = unit_quaternions(x_mpc)
    r1 = body_x_axes(x[:, 6:10])
    r1 /= np.linalg.norm(r1, axis=1, keepdims=True)
    n = weights.norm
    residual = n.nominal is not None
    k = None if k_mpc is None else np.nan_to_num(np.asarray(k_mpc, dtype=float), nan=0.0)
    if n.nominal is not None and (n.dt != dt or not np.array_equal(
            n.nominal, residual_table(x, u_mpc, k))):
        raise ValueError(f"{name}: the residual network was trained about another nominal "
                         "than the artifact's x_mpc, u_mpc (and K)")
    if k is not None and not residual:
        raise ValueError(f"{name}: K given for a network that is not anchored")
    xp = to_tube_coordinates(x, x)
    prov = {"versions": package_versions(),
            "monitor_margins": monitor_margins(dxp, xp, dt, envelope, envelope_seeds,
                                               envelope_rigs, excursions),
            **provenance}
    return PolicyArtifact(
        name=name, hidden=weights.hidden, activation=weights.activation,
        weights=tuple(np.asarray(w, dtype=float) for w in weights.layers),
        in_mean=n.in_mean.astype(float), in_std=n.in_std.astype(float),
        out_mean=n.out_mean.astype(float), out_std=n.out_std.astype(float), dt=dt,
        t=dt * np.arange(T), x_mpc=x, u_mpc=u_mpc.astype(float),
        xp_mpc=xp, dxp=monitor_half_widths(dxp, xp, dt, envelope, excursions),
        r1_mpc=r1, provenance=prov, phase=phase, aligned=aligned, residual=residual,
        k_mpc=k)


def unit_quaternions(x_mpc: np.ndarray) -> np.ndarray:
    """States (T, 13) with unit quaternions (a copy): the nominal an artifact carries."""
    x = np.array(x_mpc, dtype=float, copy=True)
    x[:, 6:10] /= np.linalg.norm(x[:, 6:10], axis=1, keepdims=True)
    return x


def export_policy(path: str | Path, art: PolicyArtifact) -> Path:
    p = Path(path)
    save_policy(p, art)
    return p


