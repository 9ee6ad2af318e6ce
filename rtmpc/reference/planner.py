"""The safe reference generator: trajectory spec -> x_ref, u_ref on the control grid -> artifact.

Smooth parts are minimum-snap polynomials through the waypoints with states and inputs from
differential flatness; flips are inserted at their waypoints from the trajectory optimisation
of rtmpc.flipopt (one solve per flip waypoint, reused for consecutive flips there). The whole
reference rests on the ground for a short dwell at both ends, with the thrust spun up from
zero before liftoff and down after touchdown. It is refused (ReferenceViolation) if it leaves
X_ref or U_ref. Time grid: t_k = k dt from the start of the ground dwell (s).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocol import ConfigError, ReferenceArtifact, save_reference
from robot_model import (
    DEFAULT_ACTUATORS_TOML,
    DEFAULT_ROBOT_TOML,
    RobotParams,
    body_deviation_angle,
    load_actuators,
    load_robot_params,
    quat_mul,
    quat_to_rotmat,
)
from robot_model.dynamics import dynamics
from rtmpc.problem import (
    DEFAULT_RTMPC_TOML,
    ConstraintSets,
    RtmpcConfig,
    build_sets,
    check_reference,
    load_rtmpc_config,
)
from rtmpc.reference.figures import plot_reference
from rtmpc.reference.flatness import flat_to_state
from rtmpc.reference.flipopt import hover_state, optimize_flip
from rtmpc.reference.minsnap import min_snap
from rtmpc.reference.trajectories import TrajectorySpec, library_path, load_trajectory

DT = 0.005  # s, the paper's control (simulation) step
TAU_Z_TOL = 1e-9  # N m; the flat yaw torque must vanish (torque authority is ~1e-4 N m)


@dataclass(frozen=True)
class PlannedReference:
    """The artifact plus what the generator knows about it.

    airborne (T,) bool: samples between liftoff and touchdown. stats: headline figures in SI.
    """

    artifact: ReferenceArtifact
    airborne: np.ndarray
    stats: dict[str, Any] = field(default_factory=dict)


def file_hash(paths: list[Path]) -> str:
    """sha256 over the bytes of the given files (in order), hex, first 16 digits."""
    h = hashlib.sha256()
    for p in paths:
        h.update(p.name.encode())
        h.update(Path(p).read_bytes())
    return h.hexdigest()[:16]


def _smoothstep(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def _yaw_rotate(x: np.ndarray, center: np.ndarray, q_head: np.ndarray) -> np.ndarray:
    """States x (N, 13) turned about the vertical through `center` by the heading q_head."""
    r = quat_to_rotmat(q_head)
    out = x.copy()
    out[:, 0:3] = center + (x[:, 0:3] - center) @ r.T
    out[:, 3:6] = x[:, 3:6] @ r.T
    out[:, 6:10] = quat_mul(np.broadcast_to(q_head, (len(x), 4)), x[:, 6:10])
    return out


def build_reference(spec: TrajectorySpec, params: RobotParams, cfg: RtmpcConfig,
                    f_max_cal: np.ndarray, dt: float = DT,
                    provenance: dict[str, Any] | None = None,
                    sets: ConstraintSets | None = None) -> PlannedReference:
    """Plan `spec` into a checked reference on the dt grid (raises ReferenceViolation)."""
    if sets is None:
        sets = build_sets(cfg, params, f_max_cal, spec.limits)
    wps = spec.waypoints
    times = np.array([w.t for w in wps])
    pos = np.array([w.p for w in wps])
    fixed = [({1: np.array(w.v)} if w.v is not None else {}) for w in wps]
    pp = min_snap(times, pos, [w.stop for w in wps], fixed)
    n_o = math.ceil(times[-1] / dt - 1e-9)
    t_o = np.arange(n_o + 1) * dt
    derivs = [pp.evaluate(t_o, k) for k in range(5)]
    flat = flat_to_state(params, *derivs)
    # at and after the last waypoint: exactly at rest on the ground (no polynomial round-off)
    after = t_o >= times[-1] - 1e-12
    flat.x[after, 0:3] = pos[-1]
    flat.x[after, 3:6] = 0.0
    flat.x[after, 10:13] = 0.0
    flat.u[after] = [params.weight, 0.0, 0.0]
    if np.max(np.abs(flat.tau_z)) > TAU_Z_TOL:
        raise ValueError(f"{spec.name}: flat yaw torque {np.max(np.abs(flat.tau_z)):.3g} N m "
                         f"is not zero (inertia not symmetric about z?)")
    xs_parts: list[np.ndarray] = []
    us_parts: list[np.ndarray] = []
    flip_info: list[dict[str, Any]] = []
    flip_windows: list[tuple[float, float]] = []
    blocks: list[tuple[float, float]] = []  # (t_o of the flip waypoint, block length)
    k_prev = 0
    sign = 1.0
    hover_u = np.array([params.weight, 0.0, 0.0])
    dwell = cfg.arena.ground_dwell if spec.ground_dwell is None else spec.ground_dwell
    n_d = round(dwell / dt)
    shift = n_d * dt  # time of liftoff in the final timeline
    for w in wps:
        if not w.flips:
            continue
        assert spec.flip is not None
        k_f = round(w.t / dt)
        if abs(k_f * dt - w.t) > 1e-9:
            raise ConfigError(f"{spec.source}: flip waypoint time {w.t!r} s must be a "
                              f"multiple of dt = {dt} s")

        center = np.array(w.p)
        sol = optimize_flip(params, sets, center, spec.flip, dt)
        flip_info.append({"center": list(w.p), "duration": sol.duration,
                          "free_time": sol.free_time, **sol.stats})
        # states before the flip (up to and including the hover sample at k_f)
        xs_parts.append(flat.x[k_prev:k_f + 1] * np.r_[np.ones(6), sign * np.ones(4),
                                                       np.ones(3)])
        us_parts.append(flat.u[k_prev:k_f + 1])
        q_head = flat.x[k_f, 6:10]
        n_h = round(spec.flip.hover_between / dt)
        if n_h < 1:
            raise ConfigError(f"{spec.source}: flip.hover_between must be at least dt = {dt} s")
        block_t0 = shift + k_f * dt + sum(b for _, b in blocks)
        for i in range(w.flips):
            s_i = sign * (-1.0) ** i
            xf = _yaw_rotate(sol.x, center, q_head)
            xf[:, 6:10] *= s_i
            # the hover sample at k_f already holds x_f[0]; the flip's inputs start there
            us_parts[-1] = us_parts[-1].copy()
            us_parts[-1][-1] = sol.u[0]
            xs_parts.append(xf[1:])
            us_parts.append(np.vstack((sol.u[1:], hover_u)))
            t_start = block_t0 + i * (sol.duration + n_h * dt)
            flip_windows.append((t_start, t_start + sol.duration))
            hov = np.repeat(hover_state(center)[None], n_h, axis=0)
            hov[:, 6:10] = q_head * (-s_i)
            xs_parts.append(hov)
            us_parts.append(np.repeat(hover_u[None], n_h, axis=0))
        sign *= (-1.0) ** w.flips
        blocks.append((w.t, w.flips * (sol.duration + n_h * dt)))
        k_prev = k_f + 1
    xs_parts.append(flat.x[k_prev:] * np.r_[np.ones(6), sign * np.ones(4), np.ones(3)])
    us_parts.append(flat.u[k_prev:])
    x_air = np.vstack(xs_parts)
    u_air = np.vstack(us_parts)

    # ground dwell at both ends, thrust spun up from zero / down to zero
    spin = max(cfg.arena.spinup, 0.0)
    t_d = np.arange(n_d) * dt
    ramp_up = _smoothstep((t_d - (dwell - spin)) / spin) if spin > 0 else np.ones(n_d)
    x_start = np.repeat(x_air[:1], n_d, axis=0)
    x_end = np.repeat(x_air[-1:], n_d, axis=0)
    u_start = np.zeros((n_d, 3))
    u_start[:, 0] = params.weight * ramp_up
    u_end = np.zeros((n_d, 3))
    u_end[:, 0] = params.weight * ramp_up[::-1]
    x = np.vstack((x_start, x_air, x_end))
    u = np.vstack((u_start, u_air, u_end))
    x[:, 6:10] /= np.linalg.norm(x[:, 6:10], axis=1, keepdims=True)
    x[(x[:, 2] < 0.0) & (x[:, 2] > -1e-12), 2] = 0.0  # polynomial round-off near the ground
    t = np.arange(len(x)) * dt
    airborne = np.zeros(len(x), dtype=bool)
    airborne[n_d:n_d + len(x_air)] = True

    def to_final(t_rel: float) -> float:
        return shift + t_rel + sum(b for tf, b in blocks if tf < t_rel - 1e-12)

    names = {w.name: w.t for w in wps if w.name is not None}
    segments: list[tuple[float, float]] = []
    for sg in spec.segments:
        ends = []
        for e, off in ((sg.start, sg.start_offset), (sg.end, sg.end_offset)):
            t_rel = names[e] if isinstance(e, str) else float(e)
            ends.append(to_final(t_rel) + off)
        if not 0.0 <= ends[0] < ends[1] <= t[-1]:
            raise ConfigError(f"{spec.source}: segment {sg!r} maps to [{ends[0]:.3f}, "
                              f"{ends[1]:.3f}] s, outside the reference [0, {t[-1]:.3f}] s")
        segments.append((round(ends[0], 9), round(ends[1], 9)))
    if not segments:
        segments = [(round(flip_windows[0][0], 9),
                     round(flip_windows[-1][1] + (spec.flip.hover_between if spec.flip else 0.0),
                           9))]

    check_reference(spec.name, t, x, u, sets, airborne)
    stats = reference_stats(t, x, u, params, segments, airborne)
    stats["flips"] = flip_info
    prov = dict(provenance or {})
    prov.update({"generator": "rtmpc.plan", "kind": spec.kind, "dt": dt,
                 "ground_dwell": dwell, "spinup": spin})
    art = ReferenceArtifact(name=spec.name, dt=dt, t=t, x=x, u=u, segments=tuple(segments),
                            plane=spec.plane, flips=spec.flip_count, provenance=prov)
    return PlannedReference(artifact=art, airborne=airborne, stats=stats)


def reference_stats(t: np.ndarray, x: np.ndarray, u: np.ndarray, params: RobotParams,
                    segments: list[tuple[float, float]], airborne: np.ndarray) -> dict[str, Any]:
    """Headline figures (SI units, angles in degrees) of a reference."""
    speed = np.linalg.norm(x[:, 3:6], axis=1)
    acc = np.zeros((len(t), 3))
    acc[airborne] = dynamics(x[airborne], u[airborne], params)[:, 3:6]
    acc_n = np.linalg.norm(acc, axis=1)
    seg = np.zeros(len(t), dtype=bool)
    for a, b in segments:
        seg |= (t >= a - 1e-9) & (t <= b + 1e-9)
    dist = float(np.sum(speed[seg]) * (t[1] - t[0]))
    p_seg = x[seg, 0:3]
    return {
        "duration_s": float(t[-1]),
        "segment_s": float(sum(b - a for a, b in segments)),
        "max_speed": float(speed.max()),
        "segment_max_speed": float(speed[seg].max()),
        "segment_mean_speed": float(speed[seg].mean()),
        "segment_path_length": dist,
        "segment_extent": [float(v) for v in (p_seg.max(axis=0) - p_seg.min(axis=0))],
        "max_accel": float(acc_n.max()),
        "max_body_angle_deg": float(np.degrees(body_deviation_angle(x[:, 6:10]).max())),
        "max_rate_dps": float(np.degrees(np.linalg.norm(x[:, 10:13], axis=1).max())),
        "thrust_range_mg": [float(u[airborne, 0].min() / params.weight),
                            float(u[airborne, 0].max() / params.weight)],
        "max_torque": float(np.abs(u[:, 1:3]).max()),
        "extent_min": [float(v) for v in x[:, 0:3].min(axis=0)],
        "extent_max": [float(v) for v in x[:, 0:3].max(axis=0)],
    }


def plan_file(path: str | Path, dt: float = DT, robot_toml: str | Path = DEFAULT_ROBOT_TOML,
              actuators_toml: str | Path = DEFAULT_ACTUATORS_TOML,
              rtmpc_toml: str | Path = DEFAULT_RTMPC_TOML) -> PlannedReference:
    """Plan one trajectory file with the given configuration files."""
    spec = load_trajectory(path)
    params = load_robot_params(robot_toml)
    bank, _ = load_actuators(actuators_toml)
    cfg = load_rtmpc_config(rtmpc_toml)
    cfg_files = [Path(path), Path(rtmpc_toml), Path(robot_toml), Path(actuators_toml)]
    prov = {"config_hash": file_hash(cfg_files),
            "configs": {p.name: file_hash([p]) for p in cfg_files},
            "versions": _versions(spec.kind)}
    return build_reference(spec, params, cfg, bank.f_max, dt, prov)


def plan_named(name: str, dt: float = DT) -> PlannedReference:
    """Plan a library trajectory by name with the default configuration."""
    return plan_file(library_path(name), dt)


def _versions(kind: str) -> dict[str, str]:
    out = {"numpy": np.__version__}
    if kind == "flip":
        import casadi  # casadi: loaded only to record its version for a flip

        out["casadi"] = str(getattr(casadi, "__version__", "unknown"))
    return out


def write_reference(planned: PlannedReference, out_dir: str | Path,
                    plot: bool = True) -> list[Path]:
    """Write NAME.npz (the protocol artifact) and, with `plot`, NAME.png into out_dir."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    name = planned.artifact.name
    paths = [out / f"{name}.npz"]
    save_reference(paths[0], planned.artifact)
    if plot:
        paths.append(out / f"{name}.png")
        plot_reference(planned.artifact, paths[1])
    return paths
