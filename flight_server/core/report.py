"""What the flight core reports: the per-tick flight-log record and the status sections.

The record is one flat row of numbers, short strings and lists. The status sections are the
blocks of the control port's status reply. Each is built from the parts it reports on.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from flight_server.control import FloorTiltLimit, TakeoffAnchor, ThrustGain, TubeStatus
from flight_server.core.modes import Mode, ModeState
from flight_server.core.primitives import Primitive
from flight_server.estimator import Estimate
from flight_server.sync import MocapIngest, MocapSample, PhaseLock
from protocol import DacCommand, PolicyArtifact, ReferenceArtifact
from realtime import RingStats, to_ms, to_us

_NOT_REJECTED = ("accepted", "datagrams", "gap", "frames_missed", "resync", "relock",
                "other_bodies", "late")
"""Mocap counters that are not rejections; every other counter is one."""


def tick_record(now: float, state: ModeState, t0: float, est: Estimate, u: np.ndarray,
                amps: np.ndarray, saturated: int, tube: TubeStatus | None,
                mocap_age_s: float, ref_p: np.ndarray | None = None) -> dict[str, Any]:
    """One flight-log row at `now` (s).

    state: the mode. t0: core time of the track's t = 0 (s). u: the commanded wrench (3,).
    amps: the four amplitudes (4,). saturated: the allocator's bitmask. tube: the tube status
    (None without a tube). mocap_age_s: time since the last pose (s), capped at 1000 s.
    ref_p: the reference position flown now (3,) m world, in TRACKING (None otherwise).
    """
    return {
        "t": now,
        "mode": str(state),
        "t_traj": (now - t0) if state.mode is Mode.TRACKING else -1.0,
        "est_p": est.p.tolist(), "est_v": est.v.tolist(), "est_q": est.q.tolist(),
        "est_omega": est.omega.tolist(), "est_tau_ext": est.tau_ext.tolist(),
        "est_f_ext": est.f_ext.tolist(), "est_healthy": est.healthy,
        "u": u.tolist(),
        "amps": amps.tolist(),
        "saturated": saturated,
        "tube_inside": None if tube is None else tube.inside,
        "tube_margin": None if tube is None else tube.margin,
        "mocap_age": min(mocap_age_s, 1e3),
        "ref_p": None if ref_p is None else ref_p.tolist(),
    }


def pose_record(s: MocapSample, body: str) -> dict[str, Any]:
    """The /mocap message of one accepted pose (protocol.flightlog_channels)."""
    t_stamp = s.t_stamp
    return {"t": s.t_arrival, "t_stamp": None if t_stamp != t_stamp else t_stamp,
            "frame": s.frame, "gap": s.gap, "p": s.p.tolist(), "q": s.q.tolist(),
            "body": body}


def command_record(cmd: DacCommand, t_cycle: float, wrench: np.ndarray,
                   wrench_cal: np.ndarray) -> dict[str, Any]:
    """The /dac message of one DAC command sent at cmd.sent_at (s).

    t_cycle: the phase lock's host time of the cycle's start (s). wrench: the commanded
    [F, tau_x, tau_y] (3,) the amplitudes were allocated from. wrench_cal: the wrench the
    calibration says they produce (3,).
    """
    return {"t": cmd.sent_at, "seq": cmd.seq, "cycle": cmd.cycle, "t_cycle": t_cycle,
            "amps": list(cmd.amplitudes), "flags": cmd.flags, "wrench": wrench.tolist(),
            "wrench_cal": wrench_cal.tolist()}


def mocap_status(mocap: MocapIngest, now: float) -> dict[str, Any]:
    """The `mocap` block: datagram counts, pose rate (Hz) and age (ms), the frame clock."""
    c = mocap.counters
    rejected = sum(v for k, v in c.items() if k not in _NOT_REJECTED)
    return {"received": c.get("datagrams", 0), "accepted": c.get("accepted", 0),
            "rejected": rejected, "duplicates": c.get("duplicate", 0),
            "out_of_order": c.get("out_of_order", 0), "gaps": c.get("gap", 0),
            "resyncs": c.get("resync", 0),
            "rate_hz": round(mocap.rate_hz(now), 1),
            "age_ms": to_ms(mocap.age_s(now)),
            "frame_clock": mocap.clock.status()}


def dac_status(phase: PhaseLock, now: float, sent: int | None) -> dict[str, Any]:
    """The `dac` block: the phase lock's status at `now` (s).

    sent: the commands sent, when the phase lock does not count them all (sending every
    tick). None keeps the phase lock's own count.
    """
    dac = phase.status(now)
    dac["lost"] = bool(dac["lost"])
    if sent is not None:
        dac["sent"] = sent
    return dac


def latency_status(latency: RingStats) -> dict[str, Any]:
    """The `latency_us` block: mocap-arrival-to-DAC-send percentiles (us)."""
    lat50, lat99 = latency.percentiles((50.0, 99.0))
    return {"mocap_to_dac_p50": to_us(lat50), "mocap_to_dac_p99": to_us(lat99)}


def estimate_status(est: Estimate) -> dict[str, Any]:
    """The `estimate` block, rounded for display."""
    return {"p": est.p.round(5).tolist(), "v": est.v.round(4).tolist(),
            "q": est.q.round(5).tolist(), "omega": est.omega.round(3).tolist(),
            "tau_ext": est.tau_ext.tolist(), "f_ext": est.f_ext.tolist(),
            "healthy": est.healthy}


def anchor_status(anchor: TakeoffAnchor | None) -> dict[str, Any] | None:
    """The takeoff anchor's last liftoff (None when the anchor is off)."""
    if anchor is None:
        return None
    return {"active": anchor.active, "lifted_at_s": anchor.lifted_at,
            "offset_at_lift_m": anchor.offset_at_lift.round(5).tolist()}


def floor_tilt_status(limit: FloorTiltLimit | None) -> dict[str, Any] | None:
    """The floor tilt limit in this flight (None when it is off): the policy updates whose
    torque it held back and its cap (deg)."""
    if limit is None:
        return None
    return {"limited_updates": limit.engaged, "max_tilt_deg": limit.cfg.max_tilt_deg}


def thrust_gain_status(gain: ThrustGain | None) -> dict[str, Any] | None:
    """The in-flight thrust gain (None when it is off): eta and its updates in this flight
    (1.0 and 0 on the ground)."""
    if gain is None:
        return None
    return {"eta": round(gain.eta, 5), "updates": gain.updates}


def library_list(references: Mapping[str, ReferenceArtifact],
                 policies: Mapping[str, PolicyArtifact]) -> dict[str, Any]:
    """The `list` reply: every library trajectory, its duration (s), whether a policy is
    loaded for it, its maneuver segments (s) and flips."""
    return {"trajectories": [
        {"name": n, "duration_s": round(r.duration, 3), "policy": n in policies,
         "segments": [list(s) for s in r.segments], "flips": r.flips}
        for n, r in sorted(references.items())]}


def _same_reference(a: ReferenceArtifact, b: ReferenceArtifact) -> bool:
    return a.dt == b.dt and all(np.array_equal(x, y) for x, y in
                                ((a.t, b.t), (a.x, b.x), (a.u, b.u)))


def _same_policy(a: PolicyArtifact, b: PolicyArtifact) -> bool:
    arrays = ("in_mean", "in_std", "out_mean", "out_std", "t", "x_mpc", "u_mpc", "dxp")
    return (a.hidden == b.hidden and a.activation == b.activation and a.aligned == b.aligned
            and a.residual == b.residual and a.phase == b.phase
            and all(np.array_equal(x, y) for x, y in zip(a.weights, b.weights, strict=True))
            and all(np.array_equal(getattr(a, k), getattr(b, k)) for k in arrays))


def library_changes(old_refs: Mapping[str, ReferenceArtifact],
                    old_pols: Mapping[str, PolicyArtifact],
                    refs: Mapping[str, ReferenceArtifact],
                    pols: Mapping[str, PolicyArtifact]) -> dict[str, list[str]]:
    """What a `reload` changes: trajectory names added, removed and changed (its reference
    or its policy differs, or a policy was added or removed for it), each sorted."""
    added = sorted(set(refs) - set(old_refs))
    removed = sorted(set(old_refs) - set(refs))
    changed = []
    for n in sorted(set(refs) & set(old_refs)):
        pa, pb = old_pols.get(n), pols.get(n)
        if not _same_reference(old_refs[n], refs[n]) or (pa is None) != (pb is None) \
                or (pa is not None and pb is not None and not _same_policy(pa, pb)):
            changed.append(n)
    return {"added": added, "removed": removed, "changed": changed}


def queue_status(current: Primitive | None,
                 queue: Iterable[tuple[str, str, int]]) -> dict[str, Any]:
    """The `queue` reply: the primitive flying now (None) and the names queued after it
    (queue: (name, controller, rate Hz) entries)."""
    return {"current": current.name if current is not None else None,
            "queue": [n for n, _, _ in queue]}
