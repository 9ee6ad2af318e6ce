"""What `rtmpc identify` writes: a scenario TOML of the identified rig, a companion JSON with
the 95 % interval of every parameter, and the table it prints.

The scenario extends nominal and sets the keys the emulator reads (plant_emulator.scenario):
[plant] mass_scale, inertia_scale; [actuator] cutoff_hz, delay, mapping_error; [vicon]
latency; [wind] speed, azimuth_deg, elevation_deg (the steady external force as the steady
air flow whose drag c_tra v_air makes it). The loop's total delay is split with the lab's
own Vicon latency (configs/estimator.toml `latency_s`): the pose record cannot split it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from robot_model import RobotParams
from rtmpc.identify.fit import NAMES, START, Fit

WEIGHING = 0.002
"""Spread of mass_scale in the identified rig's family: a lab balance's ~1.5 mg (assumed)."""
WHY = "95 % interval of rtmpc identify"
UNITS = {"mass_scale": "", "inertia_scale": "", "cutoff_hz": "Hz", "total_delay_ms": "ms",
         **{f"mapping_error_{i}": "" for i in range(1, 5)}}

NOT_IDENTIFIABLE = {
    "mass_scale": "held at the weighed mass (--mass): thrust over mass is what moves the "
                  "robot, and the only mass-only term, the translational drag, has unknown "
                  "parts of its own (tether drag, inflow lift loss)",
    "vicon_latency": "not separable from the actuator delay: two pure delays in series act "
                     "as one; the total is fitted, the lab's measured Vicon latency "
                     "(configs/estimator.toml) takes its share",
    "arm_scale": "only arm / inertia sets the angular response: arms are taken as configured "
                 "and inertia_scale carries their ratio",
    "amplifier_gain_error": "scales a module's lift like its calibration error: "
                            "mapping_error carries both",
    "cutoff_hz": "weakly identifiable: below the ~8 Hz the mocap noise leaves, the "
                 "Butterworth acts as a delay of sqrt(2) / (2 pi cutoff), which trades "
                 "against the pure delay (see its interval)",
}


CUTOFF_CI_MAX = 0.5
"""A fitted cutoff whose 95 % interval is wider than this fraction of its value is not
identified: the rig is written with the assumed cutoff (the fit's prior, ASSUMED_CUTOFF_HZ)
and its delay takes the fitted filter's lag beyond it."""
ASSUMED_CUTOFF_HZ = float(START[1])
"""Hz: the actuator cutoff assumed before any fit (rtmpc.identify.fit.START)."""


def butterworth_lag(cutoff_hz: float) -> float:
    """s: the low-frequency group delay sqrt(2) / (2 pi fc) of a 2nd-order Butterworth."""
    return math.sqrt(2.0) / (2.0 * math.pi * cutoff_hz)


def cutoff_identified(fit: Fit) -> bool:
    """Whether the fit's cutoff interval is tight enough to write (CUTOFF_CI_MAX)."""
    return bool(fit.ci95["cutoff_hz"] <= CUTOFF_CI_MAX * fit.values["cutoff_hz"])


def rig_values(fit: Fit, robot: RobotParams, vicon_latency: float) -> dict[str, Any]:
    """The scenario keys of the identified rig, SI (delay and latency in s). A cutoff that is
    not identified (cutoff_identified) is written as ASSUMED_CUTOFF_HZ, and the fitted
    filter's lag beyond that one's goes into the delay, so the rig keeps the fitted total
    lag."""
    v = fit.values
    total = v["total_delay_ms"] * 1e-3
    cutoff = v["cutoff_hz"]
    if not cutoff_identified(fit):
        cutoff = ASSUMED_CUTOFF_HZ
        total += butterworth_lag(v["cutoff_hz"]) - butterworth_lag(ASSUMED_CUTOFF_HZ)
    f = np.asarray(fit.f_ext, dtype=float)
    wind = f / robot.drag_translational
    speed = float(np.linalg.norm(wind))
    horiz = float(math.hypot(wind[0], wind[1]))
    return {
        "plant": {"mass_scale": v["mass_scale"], "inertia_scale": v["inertia_scale"]},
        "actuator": {"cutoff_hz": cutoff, "delay": max(total - vicon_latency, 0.0),
                     "mapping_error": [v[f"mapping_error_{i}"] for i in range(1, 5)]},
        "vicon": {"latency": vicon_latency},
        "wind": {"speed": speed,
                 "azimuth_deg": math.degrees(math.atan2(wind[1], wind[0])) if speed else 0.0,
                 "elevation_deg": math.degrees(math.atan2(wind[2], horiz)) if speed else 0.0},
    }


NOMINAL_ACTUATOR_DELAY = 0.0025
"""s: the nominal rig's actuator delay (configs/scenarios/nominal.toml [actuator] delay, behind
its 100 Hz cutoff), the one the controllers were tuned on and the policies trained around."""
NOMINAL_ACTUATION_DELAY = 0.003
"""s: the server's configured cycle-start-to-force delay for that rig ([core]
actuation_delay_ms, 3 ms)."""
PREDICT_MIN_EXCESS = 0.003
"""s: an identified actuator lag (delay plus the filter's low-frequency lag) this far beyond
nominal's asks for the controllers' prediction. Less is inside what the policies were trained
over (nominal's family: +-0.75 ms of delay, 80-120 Hz) plus what the fit resolves (on ten
held-out nominal rigs the identified excess reached 2.7 ms, the effective delay's error 1.8 ms
at most, docs/results/identify.md); a loop 10 ms slower is far beyond it."""


def server_core(fit: Fit, robot: RobotParams, vicon_latency: float) -> dict[str, float]:
    """[core] keys of the server config for the identified rig (`server_core_for` its
    scenario's actuator delay and cutoff)."""
    act = rig_values(fit, robot, vicon_latency)["actuator"]
    return server_core_for(act["delay"], act["cutoff_hz"])


def server_core_for(actuator_delay: float, cutoff_hz: float = ASSUMED_CUTOFF_HZ
                    ) -> dict[str, float]:
    """[core] keys of the server config for a rig whose actuator has `actuator_delay` (s)
    behind a `cutoff_hz` filter (an identified scenario's [actuator] delay and cutoff_hz):
    where its lag (delay + butterworth_lag) exceeds nominal's by PREDICT_MIN_EXCESS or more,
    the controllers predict the state over the excess (predict_ahead_ms) and the UKF is told
    the commands act that much later (actuation_delay_ms raised by as much); {} otherwise.
    ms, rounded to 0.1 ms."""
    excess = (float(actuator_delay) + butterworth_lag(cutoff_hz)
              - NOMINAL_ACTUATOR_DELAY - butterworth_lag(ASSUMED_CUTOFF_HZ))
    if excess < PREDICT_MIN_EXCESS:
        return {}
    return {"actuation_delay_ms": round(1e3 * (NOMINAL_ACTUATION_DELAY + excess), 1),
            "predict_ahead_ms": round(1e3 * excess, 1)}


CI_LIMITS = {"mapping_error": 0.15, "inertia_scale": 0.25}
"""95 % half-widths beyond which a fit says nothing about the parameter: three times what the
fit gives on held-out rigs' sysid flights flown well (calibration 0.05, inertia 0.06,
docs/results/identify.md). A fit past them comes from flights that did not excite the robot
as `sysid` means to (a loop too slow for the gains flown, a robot that drifted off its
reference): fly them again."""


def untrusted(fit: Fit) -> list[str]:
    """Why the fit cannot be used (CI_LIMITS), [] when it can."""
    out = []
    cal = max(fit.ci95[f"mapping_error_{i}"] for i in range(1, 5))
    if cal > CI_LIMITS["mapping_error"]:
        out.append(f"calibration errors +-{cal:.3g} (95 %), beyond "
                   f"+-{CI_LIMITS['mapping_error']:g}")
    if fit.ci95["inertia_scale"] > CI_LIMITS["inertia_scale"]:
        out.append(f"inertia scale +-{fit.ci95['inertia_scale']:.3g} (95 %), beyond "
                   f"+-{CI_LIMITS['inertia_scale']:g}")
    return out


def _server_lines(fit: Fit, robot: RobotParams, vicon_latency: float) -> list[str]:
    keys = server_core(fit, robot, vicon_latency)
    if not keys:
        return []
    return ["# The flight server for this rig (its config's [core], docs/bringup.md step 4): the",
            "# actuator delay is beyond the one the controllers were tuned and trained for, so",
            "# they act on the state predicted over the excess:",
            *[f"#   {k} = {v:g}" for k, v in keys.items()], ""]


def _fmt(x: float) -> str:
    return f"{x:.6g}"


def scenario_toml(fit: Fit, robot: RobotParams, vicon_latency: float, name: str,
                  logs: list[str]) -> str:
    """The scenario file's text (extends nominal; the intervals in the companion JSON).

    `extends = "nominal"` finds nominal.toml beside the file, else the shipped
    configs/scenarios/nominal.toml (plant_emulator.scenario), wherever the file is written."""
    r = rig_values(fit, robot, vicon_latency)
    ci = fit.ci95
    me = ", ".join(_fmt(x) for x in r["actuator"]["mapping_error"])
    me_ci = ", ".join(f"{ci[f'mapping_error_{i}']:.3g}" for i in range(1, 5))
    f = fit.f_ext
    cut_spread = min(ci["cutoff_hz"] / max(fit.values["cutoff_hz"], 1.0), 0.5)
    cut = r["actuator"]["cutoff_hz"]
    if cutoff_identified(fit):
        cut_line = f"cutoff_hz = {_fmt(cut)}   # +-{ci['cutoff_hz']:.3g} Hz"
        delay_note = "Vicon latency below"
        cut_family = f"cutoff_hz = {{ scale = {cut_spread:.4g}, why = \"{WHY}, at most 50 %\" }}"
    else:
        cut_line = (f"cutoff_hz = {_fmt(cut)}   # assumed: not identified "
                    f"({_fmt(fit.values['cutoff_hz'])} +-{ci['cutoff_hz']:.3g} Hz)")
        delay_note = ("Vicon latency below, plus the fitted filter's lag beyond the "
                      "assumed cutoff's")
        cut_family = ('cutoff_hz = { scale = 0.5, why = "not identified: the assumed '
                      'cutoff, +-50 %" }')
    return "\n".join([
        f"# {name}: a rig identified by `rtmpc identify` from its own flight logs:",
        *[f"#   {p}" for p in logs],
        "# 95 % intervals in the companion .json; what a flight cannot identify is held at",
        "# nominal's values (docs/bringup.md, \"What the fit cannot tell apart\").",
        *_server_lines(fit, robot, vicon_latency),
        'extends = "nominal"',
        f'name = "{name}"',
        'description = "identified from sysid flights (rtmpc identify)"',
        "",
        "[plant]",
        f"mass_scale = {_fmt(r['plant']['mass_scale'])}   # held: the weighed mass",
        f"inertia_scale = {_fmt(r['plant']['inertia_scale'])}   "
        f"# +-{ci['inertia_scale']:.3g} (95 %); arms as configured",
        "",
        "[actuator]",
        cut_line,
        f"delay = {_fmt(r['actuator']['delay'])}   # s: total loop delay "
        f"{fit.values['total_delay_ms']:.3f} +-{ci['total_delay_ms']:.3g} ms less the "
        + delay_note,
        f"mapping_error = [{me}]   # +-[{me_ci}]",
        "",
        "[vicon]",
        f"latency = {_fmt(vicon_latency)}   # s: the lab's measured latency "
        "(not separable from the actuator delay)",
        "",
        "[wind]",
        f"# the steady external force [{f[0]:.3g}, {f[1]:.3g}, {f[2]:.3g}] N (world) as the",
        "# steady air flow whose drag makes it (F = c_tra v_air); nominal's tether stays in",
        f"speed = {_fmt(r['wind']['speed'])}",
        f"azimuth_deg = {_fmt(r['wind']['azimuth_deg'])}",
        f"elevation_deg = {_fmt(r['wind']['elevation_deg'])}",
        "",
        "# The rig's uncertainty as its family (plant_emulator.rig; --rig-seed draws a member):",
        "# the identified parameters vary by their 95 % intervals, the rest as nominal's.",
        "[rig.plant]",
        f'mass_scale = {{ add = {WEIGHING:g}, why = "a weighing to ~1.5 mg (assumed)" }}',
        f"inertia_scale = {{ add = {ci['inertia_scale']:.4g}, why = \"{WHY}\" }}",
        "",
        "[rig.actuator]",
        cut_family,
        f"delay = {{ add = {min(ci['total_delay_ms'] * 1e-3, 0.5 * r['actuator']['delay']):.4g}"
        f', why = "{WHY} of the total delay, at most half the delay" }}',
        f"mapping_error = {{ add = {max(ci[f'mapping_error_{i}'] for i in range(1, 5)):.4g}, "
        f'why = "{WHY}, the widest module\'s" }}',
        "",
    ])


def companion(fit: Fit, robot: RobotParams, vicon_latency: float, logs: list[str]
              ) -> dict[str, Any]:
    """The companion JSON: values, 95 % half-widths, units, residuals, what is not
    identifiable and why, and the scenario keys written."""
    return {"logs": logs, "values": fit.values, "ci95": fit.ci95, "units": UNITS,
            "f_ext_N": [float(x) for x in fit.f_ext], "residual_rms": fit.rms,
            "rows": fit.n_rows, "optimizer": fit.message,
            "scenario": rig_values(fit, robot, vicon_latency),
            "server_core": server_core(fit, robot, vicon_latency),
            "not_identifiable": NOT_IDENTIFIABLE}


def table(fit: Fit) -> str:
    """The fit and its residuals as a text table."""
    lines = [f"{'parameter':<18} {'fit':>10} {'95 % +-':>10}  unit"]
    for n in NAMES:
        lines.append(f"{n:<18} {fit.values[n]:>10.4f} {fit.ci95[n]:>10.4f}  {UNITS[n]}"
                     + ("   (held)" if n == "mass_scale" else ""))
    f = fit.f_ext
    lines.append(f"{'steady force':<18} [{f[0]:.2e}, {f[1]:.2e}, {f[2]:.2e}] N world")
    lines.append(f"residual RMS: {fit.rms['accel_ms2']:.4f} m/s^2 (translation), "
                 f"{fit.rms['angular_accel_rads2']:.2f} rad/s^2 (rotation), "
                 f"{fit.n_rows} pose rows")
    lines.append("not identifiable from such flights:")
    lines += [f"  {k}: {why}" for k, why in NOT_IDENTIFIABLE.items()]
    return "\n".join(lines)


def write(fit: Fit, robot: RobotParams, vicon_latency: float, out: Path, logs: list[str]
          ) -> tuple[Path, Path]:
    """Write OUT (scenario TOML) and OUT with .json (intervals). Returns both paths."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(scenario_toml(fit, robot, vicon_latency, out.stem, logs))
    js = out.with_suffix(".json")
    js.write_text(json.dumps(companion(fit, robot, vicon_latency, logs), indent=2) + "\n")
    return out, js
