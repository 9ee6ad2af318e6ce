"""HIL flight plots in the style of the paper's figures (matplotlib, Agg).

Time series (trajectory time, t = 0 at TRACKING entry): position x, y, z, speed, body
deviation angle, and acceleration magnitude (angular speed for flips), desired (black,
dashed) against flown (one colour per axis, repeats in lighter shades), the maneuver segments
shaded. The path: the flown path in the trajectory's plane (xz or xy) over the desired one.
Units as the paper: cm, cm/s, degrees, m/s^2, deg/s.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from protocol import ReferenceArtifact
from robot_model import body_deviation_angle

_AXES = {"x": 0, "y": 1, "z": 2}
_COLORS = ("C0", "C1", "C2")


@dataclass(frozen=True)
class FlownRun:
    """One repeat for plotting: tau (N,) trajectory time (s), x (N, 13) true states."""

    tau: np.ndarray
    x: np.ndarray


def _accel(tau: np.ndarray, v: np.ndarray) -> np.ndarray:
    dt = np.gradient(tau)
    return np.linalg.norm(np.gradient(v, axis=0) / np.maximum(dt, 1e-9)[:, None], axis=1)


def _lighter(color: str, k: int, n: int) -> tuple[float, float, float, float]:
    """The k-th of n repeats: the first in full colour, later ones paler."""
    from matplotlib.colors import to_rgba  # matplotlib: loaded only when a plot is drawn

    r, g, b, _ = to_rgba(color)
    f = 0.0 if n <= 1 else 0.6 * k / (n - 1)
    return (r + (1 - r) * f, g + (1 - g) * f, b + (1 - b) * f, 1.0)


def _window(ref: ReferenceArtifact, pad: float = 0.3) -> tuple[float, float]:
    return (-pad, ref.duration + pad)


def plot_flight(ref: ReferenceArtifact, runs: list[FlownRun], path: Path,
                title: str = "") -> Path:
    """Time series PNG (see module docstring). Returns path."""
    import matplotlib  # matplotlib: loaded only when a plot is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # matplotlib: likewise

    lo, hi = _window(ref)
    fig, axes = plt.subplots(4, 1, figsize=(9, 9.5), sharex=True, constrained_layout=True)
    ax_p, ax_v, ax_a, ax_c = axes
    tr = ref.t
    n = len(runs)
    for i in range(3):
        ax_p.plot(tr, 100 * ref.x[:, i], color="k", ls="--", lw=1.0)
    ax_v.plot(tr, 100 * np.linalg.norm(ref.x[:, 3:6], axis=1), "k--", lw=1.0, label="desired")
    ax_a.plot(tr, np.degrees(body_deviation_angle(ref.x[:, 6:10])), "k--", lw=1.0)
    flips = ref.flips > 0
    if flips:
        ax_c.plot(tr, np.degrees(np.linalg.norm(ref.x[:, 10:13], axis=1)), "k--", lw=1.0)
    else:
        ax_c.plot(tr, _accel(tr, ref.x[:, 3:6]), "k--", lw=1.0)
    for k, run in enumerate(runs):
        sel = (run.tau >= lo) & (run.tau <= hi)
        tau, x = run.tau[sel], run.x[sel]
        if tau.size < 2:
            continue
        for i, lab in enumerate("xyz"):
            ax_p.plot(tau, 100 * x[:, i], color=_lighter(_COLORS[i], k, n), lw=1.0,
                      label=lab if k == 0 else None)
        col = _lighter("C3", k, n)
        ax_v.plot(tau, 100 * np.linalg.norm(x[:, 3:6], axis=1), color=col, lw=1.0,
                  label="flown" if k == 0 else None)
        ax_a.plot(tau, np.degrees(body_deviation_angle(x[:, 6:10])), color=col, lw=1.0)
        if flips:
            ax_c.plot(tau, np.degrees(np.linalg.norm(x[:, 10:13], axis=1)), color=col, lw=1.0)
        else:
            ax_c.plot(tau, _accel(tau, x[:, 3:6]), color=col, lw=0.8)
    ax_p.set_ylabel("position (cm)")
    ax_p.legend(loc="upper right", ncol=3, fontsize=8, title="dashed: desired",
                title_fontsize=8)
    ax_v.set_ylabel("speed (cm/s)")
    ax_v.legend(loc="upper right", fontsize=8)
    ax_a.set_ylabel("body angle (deg)")
    ax_c.set_ylabel("angular speed (deg/s)" if flips else "acceleration (m/s$^2$)")
    ax_c.set_xlabel("time (s)")
    if not flips:
        # an impact after a kill or crash would dwarf the maneuver: scale to the flight
        top = [float(np.max(_accel(tr, ref.x[:, 3:6])))]
        for run in runs:
            near = np.zeros(run.tau.shape, dtype=bool)
            for a, b in ref.segments:
                near |= (run.tau >= a - 0.3) & (run.tau <= b + 0.3)
            if np.count_nonzero(near) > 2:
                top.append(float(np.max(_accel(run.tau[near], run.x[near, 3:6]))))
        ax_c.set_ylim(0.0, 1.3 * max(top) + 0.5)
    for ax in axes:
        for a, b in ref.segments:
            ax.axvspan(a, b, color="0.88", zorder=0)
        ax.grid(alpha=0.3)
        ax.set_xlim(lo, hi)
    if title:
        fig.suptitle(title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_path(ref: ReferenceArtifact, runs: list[FlownRun], path: Path, title: str = "") -> Path:
    """The flown path in the trajectory's plane (cm) over the desired one. Returns path."""
    import matplotlib  # matplotlib: loaded only when a plot is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # matplotlib: likewise

    plane = ref.plane if ref.plane in ("xy", "xz", "yz") else "xz"
    i, j = _AXES[plane[0]], _AXES[plane[1]]
    fig, ax = plt.subplots(figsize=(6, 5.5), constrained_layout=True)
    ax.plot(100 * ref.x[:, i], 100 * ref.x[:, j], "k--", lw=1.2, label="desired")
    n = len(runs)
    for k, run in enumerate(runs):
        seg = np.zeros(run.tau.shape, dtype=bool)
        for a, b in ref.segments:
            seg |= (run.tau >= a) & (run.tau <= b)
        sel = (run.tau >= 0.0) & (run.tau <= ref.duration + 0.3)
        col = _lighter("C3", k, n)
        ax.plot(100 * run.x[sel, i], 100 * run.x[sel, j], color=col, lw=0.7, alpha=0.6)
        ax.plot(100 * run.x[seg, i], 100 * run.x[seg, j], color=col, lw=1.4,
                label="flown (segment bold)" if k == 0 else None)
    ax.set_xlabel(f"{plane[0]} (cm)")
    ax.set_ylabel(f"{plane[1]} (cm)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    if title:
        ax.set_title(title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
