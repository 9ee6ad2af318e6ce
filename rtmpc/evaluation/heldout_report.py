"""The held-out figures as markdown (docs/results/heldout.md) and as a plot of RMS per rig."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rtmpc.evaluation.heldout import CONTROLLERS

PLOT = "heldout_rms.png"
"""The plot's file name beside heldout.md."""
SUCCESS_TARGET = 0.98
"""NN success rate the held-out rigs must reach on every experiment."""
EXPERT_RATIO_TARGET = 1.10
"""NN RMS over the expert's on the same rigs."""
BASELINE_EXPERIMENTS = ("figure8", "circle", "flip", "flips_10",
                        "repeated_saccade_wind_160", "repeated_saccade_mapping_error_33")
"""Experiments where the NN's RMS must not exceed the baseline's."""


def _f(v: Any, nd: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{nd}f}"


def _succ(c: dict[str, Any]) -> str:
    if not c["flights"]:
        return "-"
    return f"{c['successes']}/{c['flights']}"


def render_heldout(doc: dict[str, Any]) -> str:
    """Markdown of `rtmpc heldout`'s summary document (its summary and paper rows)."""
    summary: dict[str, dict[str, Any]] = doc["summary"]
    lines = [
        "# Rigs it was not tuned on",
        "",
        f"Regenerate: `{doc['command']}` (lockstep, resumable; rig seeds from 1000, emulator "
        "seeds from 100000: hil/seeds.py keeps them apart from every training seed).",
        "",
        "Each rig is one draw of the scenario's rig family (`[rig]` in "
        "configs/scenarios/nominal.toml). The NN flies as deployed, with the tube monitor and "
        "the fallback. The expert is the NMPC in the policy's slot without the monitor. A "
        "success is a flight completed and landed upright by the controller itself: a handover "
        "to the fallback counts as a failure, wherever it happens. RMS "
        "position error in cm over the successful flights. The ratios compare mean RMS over "
        "the rigs both controllers flew successfully.",
        "",
        "| experiment | NN success | NN RMS mean | NN RMS p90 | expert success | expert RMS "
        "| baseline success | baseline RMS | NN/expert | NN/baseline | verdict |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    misses: list[str] = []
    for exp, row in summary.items():
        empty = {"flights": 0}
        nn, ex, bl = (row.get(c, empty) for c in ("nn", "expert", "baseline"))
        why = []
        if nn["flights"] and nn["success_rate"] < SUCCESS_TARGET:
            rate = nn["success_rate"]   # a decimal where whole percents would read equal
            fmt = ".0%" if f"{rate:.0%}" != f"{SUCCESS_TARGET:.0%}" else ".1%"
            why.append(f"success {rate:{fmt}} < {SUCCESS_TARGET:{fmt}}")
        r_ex = row.get("nn_over_expert", math.nan)
        if math.isfinite(r_ex) and r_ex > EXPERT_RATIO_TARGET:
            why.append(f"NN/expert {r_ex:.3f} > {EXPERT_RATIO_TARGET:.2f}")
        r_bl = row.get("nn_over_baseline", math.nan)
        if exp in BASELINE_EXPERIMENTS and math.isfinite(r_bl) and r_bl > 1.0:
            why.append(f"NN/baseline {r_bl:.3f} > 1")
        verdict = "met" if not why else "missed: " + ", ".join(why)
        skipped = len(nn.get("not_flown", {}))
        if skipped:
            verdict += f" ({skipped} rigs not flown: the server refused `fly`)"
        if why:
            misses.append(exp)
        lines.append(
            f"| {exp} | {_succ(nn)} | {_f(nn.get('rms_mean_cm'))} | {_f(nn.get('rms_p90_cm'))} "
            f"| {_succ(ex) if ex['flights'] else '-'} | {_f(ex.get('rms_mean_cm'))} "
            f"| {_succ(bl) if bl['flights'] else '-'} | {_f(bl.get('rms_mean_cm'))} "
            f"| {_f(r_ex)} | {_f(r_bl)} | {verdict} |")
    lines += ["", f"![RMS per held-out flight]({PLOT})", ""]
    lines += ["## The paper's hardware figures, NN mean over the held-out rigs", "",
              "| experiment | metric | paper | ours (NN, held-out) | verdict |",
              "|---|---|---|---|---|"]
    for c in doc.get("paper", []):
        lines.append(f"| {c['label']} | {c['metric']} | {c['op']} {c['paper']:g} {c['unit']} "
                     f"| {_f(c['ours'])} | {'met' if c['met'] else 'missed'} |")
    fails = [(exp, c, rig, why) for exp, row in summary.items() for c in CONTROLLERS
             for rig, why in row.get(c, {}).get("failures", {}).items()]
    fails += [(exp, c, rig, f"not flown: {why}") for exp, row in summary.items()
              for c in CONTROLLERS for rig, why in row.get(c, {}).get("not_flown", {}).items()]
    if fails:
        lines += ["", "## Failed flights", "", "| experiment | controller | rig seed | what |",
                  "|---|---|---|---|"]
        lines += [f"| {e} | {c} | {r} | {w} |" for e, c, r, w in fails]
    lines += ["", f"Targets: NN success >= {SUCCESS_TARGET:.0%} on every experiment, NN/expert "
              f"<= {EXPERT_RATIO_TARGET:.2f}, NN <= baseline RMS on "
              + ", ".join(BASELINE_EXPERIMENTS) + ". "
              + (f"Missed on {len(misses)} of {len(summary)} experiments: "
                 + ", ".join(misses) + "." if misses else "All met."), ""]
    return "\n".join(lines)


def plot_heldout(records: Sequence[dict[str, Any]], path: Path) -> None:
    """RMS position per flight, one column per experiment and controller; failures as x."""
    import matplotlib  # matplotlib: only the report draws

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # matplotlib: only the report draws

    exps = sorted({r["job"]["experiment"] for r in records})
    colors = {"nn": "tab:blue", "baseline": "tab:orange", "expert": "tab:green"}
    fig, ax = plt.subplots(figsize=(max(8.0, 1.3 * len(exps)), 4.5))
    for i, exp in enumerate(exps):
        for j, c in enumerate(CONTROLLERS):
            x0 = i + (j - 1) * 0.25
            ms = [r["metrics"] for r in records
                  if r["job"]["experiment"] == exp and r["job"]["controller"] == c]
            ok = [m["rms_position_cm"] for m in ms if m.get("success")]
            bad = [m for m in ms if not m.get("success")]
            ax.scatter([x0] * len(ok), ok, s=10, color=colors[c], alpha=0.7,
                       label=c if i == 0 else None)
            if bad:
                ax.scatter([x0] * len(bad), [0.0] * len(bad), marker="x", color=colors[c],
                           s=30)
    ax.set_xticks(range(len(exps)), exps, rotation=30, ha="right")
    ax.set_ylabel("RMS position error (cm)")
    ax.set_title("Held-out rigs: one dot per successful flight, x at 0 per failed flight")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
