"""Plots of references in the paper's style (cm, cm/s, degrees; maneuver segment shaded)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from protocol import ReferenceArtifact
from robot_model import body_deviation_angle

_AXES = {"x": 0, "y": 1, "z": 2}


def _shade(ax: object, segments: tuple[tuple[float, float], ...]) -> None:
    for a, b in segments:
        ax.axvspan(a, b, color="0.85", zorder=0)  # type: ignore[attr-defined]


def plot_reference(ref: ReferenceArtifact, path: str | Path) -> Path:
    """Write a PNG: position, speed, body deviation angle (and body rate), thrust and torques
    against time with the segments shaded, and the path in the trajectory's plane."""
    import matplotlib  # matplotlib: loaded only when a plot is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # matplotlib: likewise

    t, x, u = ref.t, ref.x, ref.u
    fig = plt.figure(figsize=(13, 8), constrained_layout=True)
    gs = fig.add_gridspec(4, 2, width_ratios=(2.2, 1))
    ax_p = fig.add_subplot(gs[0, 0])
    for i, lab in enumerate("xyz"):
        ax_p.plot(t, 100 * x[:, i], label=lab)
    ax_p.set_ylabel("position (cm)")
    ax_p.legend(loc="upper right", ncol=3, fontsize=8)
    ax_v = fig.add_subplot(gs[1, 0], sharex=ax_p)
    ax_v.plot(t, 100 * np.linalg.norm(x[:, 3:6], axis=1), color="k")
    ax_v.set_ylabel("speed (cm/s)")
    ax_a = fig.add_subplot(gs[2, 0], sharex=ax_p)
    ax_a.plot(t, np.degrees(body_deviation_angle(x[:, 6:10])), color="C3")
    ax_a.set_ylabel("body angle (deg)")
    if ref.flips:
        ax_w = ax_a.twinx()
        ax_w.plot(t, np.degrees(np.linalg.norm(x[:, 10:13], axis=1)), color="C4", lw=0.8)
        ax_w.set_ylabel("body rate (deg/s)", color="C4")
    ax_u = fig.add_subplot(gs[3, 0], sharex=ax_p)
    ax_u.plot(t, 1e3 * u[:, 0], color="k", label="F (mN)")
    ax_t = ax_u.twinx()
    ax_t.plot(t, 1e6 * u[:, 1], color="C0", lw=0.8, label="tau_x")
    ax_t.plot(t, 1e6 * u[:, 2], color="C1", lw=0.8, label="tau_y")
    ax_u.set_ylabel("thrust (mN)")
    ax_t.set_ylabel("torque (uN m)")
    ax_t.legend(loc="upper right", fontsize=8)
    ax_u.set_xlabel("time (s)")
    for ax in (ax_p, ax_v, ax_a, ax_u):
        _shade(ax, ref.segments)
        ax.grid(alpha=0.3)
    ax_path = fig.add_subplot(gs[:, 1])
    plane = ref.plane if ref.plane in ("xy", "xz", "yz") else "xz"
    i, j = _AXES[plane[0]], _AXES[plane[1]]
    ax_path.plot(100 * x[:, i], 100 * x[:, j], color="0.5", lw=0.8)
    seg = np.zeros(len(t), dtype=bool)
    for a, b in ref.segments:
        seg |= (t >= a) & (t <= b)
    ax_path.plot(np.where(seg, 100 * x[:, i], np.nan), np.where(seg, 100 * x[:, j], np.nan),
                 color="C0", lw=1.6)
    ax_path.set_xlabel(f"{plane[0]} (cm)")
    ax_path.set_ylabel(f"{plane[1]} (cm)")
    ax_path.set_aspect("equal", adjustable="datalim")
    ax_path.grid(alpha=0.3)
    ax_path.set_title(f"{ref.name}: path in the {plane}-plane")
    fig.suptitle(f"reference {ref.name} (dt = {ref.dt * 1e3:.1f} ms, "
                 f"{ref.flips} flips)" if ref.flips else
                 f"reference {ref.name} (dt = {ref.dt * 1e3:.1f} ms)")
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=90)
    plt.close(fig)
    return p
