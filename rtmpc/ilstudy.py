"""The paper's imitation-learning claim, measured (docs/imitation.md).

`rtmpc ilstudy compare [--traj saccade] [--seeds 3] [--out DIR]`: expert NMPC solves
spent versus closed-loop tracking error reached, for three ways of distilling the expert:

- SA + DAgger: BC on one demonstration + sampling augmentation, then DAgger (the candidates of
  the `rtmpc train` run: runs/train-NAME-h128-<hash>-s0/policy_i.npz);
- BC on demonstrations alone: k expert demonstrations (the NMPC on the model plant under the
  tube's disturbances W, from perturbed starts), no augmentation, no DAgger, k = 1, 2, 4, 8;
- DAgger alone: BC on the one nominal demonstration without augmentation, then DAgger.
Every point is a policy (hidden 128) flown in lockstep (nominal scenario, seeds 0..N-1).

`rtmpc ilstudy shipped [--seeds 5] [--only NAME...] [--policies DIR] [--out DIR]`:
every shipped policy (or those named, or those of another directory) and the NMPC expert on
its trajectory, nominal scenario (rtmpc.evaluate): DIR/shipped.json (rows of earlier runs into
DIR kept unless re-flown) and the table DIR/shipped.md.
`rtmpc ilstudy merge DIR... [--into docs/results]`: the rows of those runs'
shipped.json replace the same policies' rows of INTO/shipped.json, and INTO/shipped.md is
rewritten (how docs/results/shipped.md is kept when policies are evaluated in parts).
Both compare and shipped write JSON to DIR and the comparison a plot DIR/imitation_NAME.png.
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from hil import evaluate_policy
from protocol import REPO, load_policy
from robot_model import load_robot_params
from rtmpc.artifact import build_artifact
from rtmpc.chain import BUDGETS, dataset_from_demos, expert_demo, get_tube
from rtmpc.evaluation import evaluate_expert
from rtmpc.expert import (
    ModelPlant,
    Nmpc,
    input_scale,
    load_nmpc_config,
    load_tube_config,
    perturbed_start,
    run_demonstration,
)
from rtmpc.imitation import BcConfig, DaggerConfig, fit
from rtmpc.imitation.dagger import dagger
from rtmpc.problem import default_sets
from rtmpc.reference import resolve_reference


def _disturbed_demos(ref: Any, params: Any, nmpc: Any, k: int, seed: int) -> list[Any]:

    tcfg = load_tube_config()
    out = []
    for i, ss in enumerate(np.random.SeedSequence(seed).spawn(k)):
        rng = np.random.default_rng(ss)
        x0 = perturbed_start(ref.x[0], tcfg, rng)
        d = run_demonstration(nmpc, ref, ModelPlant(params, tcfg.disturbance), rng, x0=x0)
        print(f"  demonstration {i + 1}/{k}: {d.failures} failed solves", flush=True)
        out.append(d)
    return out


def compare(traj: str, seeds: int, out: Path, budget: str = "full") -> dict[str, Any]:

    out.mkdir(parents=True, exist_ok=True)
    b = BUDGETS[budget]
    ref = resolve_reference(traj)
    params = load_robot_params()
    sets = default_sets(params)
    u_set = (sets.u_mpc.G, sets.u_mpc.h)
    u_scale = input_scale(params)
    nmpc = Nmpc(load_nmpc_config(), params, u_set)
    runs = REPO / "runs"
    demo, _ = expert_demo(ref, params, nmpc, runs, 0, print)
    tube = get_tube(ref, params, demo, b.tube_rollouts, None, runs, 0, print)
    eval_seeds = list(range(seeds))
    bc_cfg = BcConfig(hidden=128, epochs=b.bc_epochs, patience=b.bc_patience,
                      max_seconds=b.bc_max_seconds, seed=0)

    def art(w: Any) -> Any:
        return build_artifact(ref.name, w, demo.dt, demo.x_mpc, demo.u_mpc, tube["dxp"],
                              {"study": True})

    def point(method: str, solves: int, a: Any, label: str) -> dict[str, Any]:
        m = evaluate_policy(ref, a, seeds=eval_seeds)
        row = {"method": method, "label": label, "expert_solves": solves,
               "success_rate": float(np.mean([r["success"] for r in m["runs"]])),
               "rms_position_cm": m["rms_position_cm"],
               "rms_per_seed": [r["rms_position_cm"] for r in m["runs"]],
               "tube_exits": m["tube_exits"]}
        print(json.dumps(row), flush=True)
        return row

    rows: list[dict[str, Any]] = []
    t0 = time.monotonic()
    # SA + DAgger: the candidates of the train run
    rdirs = sorted(runs.glob(f"train-{ref.name}-h128-*-s0"), key=lambda p: p.stat().st_mtime)
    rep = [d for d in rdirs if (d / "report.json").exists()]
    if not rep:
        raise SystemExit(f"no finished `rtmpc train {ref.name}` run under {runs}")
    report = json.loads((rep[-1] / "report.json").read_text())
    for c in report["candidates"]:
        a = load_policy(rep[-1] / f"policy_{c['index']}.npz")
        rows.append(point("SA + DAgger", c["expert_solves"], a, c["stage"]))
    # BC on demonstrations alone
    extra = _disturbed_demos(ref, params, nmpc, 7, seed=77)
    for k in (1, 2, 4, 8):
        demos = [demo, *extra[: k - 1]]
        data = dataset_from_demos(demos, demo.x_mpc, u_set, u_scale)
        r = fit(data.X, data.Y, data.step, bc_cfg, progress=f"bc {k} demos")
        rows.append(point("BC, demonstrations only", sum(d.t.size for d in demos),
                          art(r.weights), f"{k} demos"))
    # DAgger alone: BC on the nominal demonstration, no augmentation, then DAgger
    data = dataset_from_demos([demo], demo.x_mpc, u_set, u_scale)
    r0 = fit(data.X, data.Y, data.step, bc_cfg, progress="bc 1 demo")
    rows.append(point("DAgger alone", int(demo.t.size), art(r0.weights), "bc"))
    spent = [int(demo.t.size)]

    def on(step: Any) -> None:
        spent.append(spent[-1] + step.solves)
        rows.append(point("DAgger alone", spent[-1], art(step.weights), f"dagger {step.index}"))

    dcfg = DaggerConfig(iterations=b.dagger_iterations, epochs=b.ft_epochs,
                        patience=b.ft_patience, seed=1000)
    dagger(ref, nmpc, r0.weights, art, demo.x_mpc, u_set, u_scale, dcfg,
           replace(bc_cfg, seed=0), on_step=on)
    res = {"trajectory": ref.name, "eval_seeds": eval_seeds, "scenario": "nominal",
           "train_run": str(rep[-1]), "rows": rows,
           "minutes": round((time.monotonic() - t0) / 60, 1)}
    (out / f"imitation_{ref.name}.json").write_text(json.dumps(res, indent=2))
    plot(res, out / f"imitation_{ref.name}.png")
    return res


def plot(res: dict[str, Any], path: Path, expert_rms: float | None = None) -> None:
    """Two panels against expert solves spent: RMS position error of the policies whose
    flights all ended (failed flights marked), and the share of successful flights."""
    import matplotlib  # matplotlib: only the study's plot draws

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # matplotlib: only the study's plot draws

    fig, (ax, bx) = plt.subplots(2, 1, figsize=(6.5, 5.6), sharex=True,
                                 gridspec_kw={"height_ratios": [2, 1]})
    for method, mk in (("SA + DAgger", "o-"), ("BC, demonstrations only", "s--"),
                       ("DAgger alone", "^-.")):
        pts = [r for r in res["rows"] if r["method"] == method]
        if not pts:
            continue
        x = [r["expert_solves"] for r in pts]
        y = [r["rms_position_cm"] for r in pts]
        (line,) = ax.plot(x, y, mk, label=method)
        for r, xi, yi in zip(pts, x, y, strict=True):
            if r["success_rate"] < 1.0 and np.isfinite(yi):
                ax.plot([xi], [yi], "x", color="red", ms=9)
        bx.plot(x, [100.0 * r["success_rate"] for r in pts], mk, color=line.get_color(),
                label=method)
    if expert_rms is not None:
        ax.axhline(expert_rms, color="k", lw=0.8, ls=":", label="NMPC expert")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_ylabel("RMS position error (cm)")
    ax.set_title(f"{res['trajectory']}: lockstep, {len(res['eval_seeds'])} seeds, nominal "
                 "scenario (x: some flight failed; no point: every flight crashed)", fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    bx.set_ylim(-5, 105)
    bx.set_ylabel("successful flights (%)")
    bx.set_xlabel("expert NMPC solves spent")
    bx.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def shipped(seeds: int, out: Path, names: list[str] | None = None,
            policies: Path = REPO / "policies") -> list[dict[str, Any]]:

    out.mkdir(parents=True, exist_ok=True)
    rows = []
    files = sorted(policies.glob("*.npz"))
    for f in files:
        art = load_policy(f)
        if names and f.stem not in names:
            continue
        ref = resolve_reference(art.name)
        ss = list(range(seeds))
        m = evaluate_policy(ref, art, seeds=ss)
        key = f"expert-{ref.name}.json"
        ef = out / key
        if ef.exists():
            e = json.loads(ef.read_text())
        else:
            e = evaluate_expert(ref, seeds=ss)
            ef.write_text(json.dumps(e, indent=2, default=str))
        (out / f"policy-{f.stem}.json").write_text(json.dumps(m, indent=2, default=str))
        row = {"policy": f.stem, "trajectory": ref.name, "hidden": art.hidden,
               "policy_rms_cm": m["rms_position_cm"], "expert_rms_cm": e["rms_position_cm"],
               "ratio": m["rms_position_cm"] / e["rms_position_cm"],
               "policy_success": m["success"], "expert_success": e["success"],
               "flips": [r.get("flips_completed") for r in m["runs"]],
               "tube_exits": m["tube_exits"], "stage": art.provenance.get("stage"),
               "expert_solves": art.provenance.get("expert_solves_selected")}
        print(json.dumps(row), flush=True)
        rows.append(row)
    f_json = out / "shipped.json"
    if f_json.exists():  # keep the rows of policies this run did not fly
        mine = {r["policy"] for r in rows}
        rows = [r for r in json.loads(f_json.read_text()) if r["policy"] not in mine] + rows
    rows.sort(key=lambda r: r["policy"])
    f_json.write_text(json.dumps(rows, indent=2))
    (out / "shipped.md").write_text(shipped_table(rows, seeds))
    return rows


def shipped_table(rows: list[dict[str, Any]], seeds: int) -> str:
    """Markdown table of `shipped` rows: policy against expert RMS position error, the
    issue's 10 % criterion, successes, flips and tube exits."""
    def cm(v: Any) -> str:
        return "-" if v is None or not np.isfinite(v) else f"{v:.2f}"

    lines = [f"Lockstep, nominal scenario, {seeds} seeds (0..{seeds - 1}); RMS position over "
             "the maneuver segment, mean of the runs.", "",
             "| policy | hidden | stage | expert solves | policy RMS (cm) | expert RMS (cm) | "
             "ratio | within 10 % | policy success | expert success | flips | tube exits / run |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ratio = r.get("ratio")
        ok = (ratio is not None and np.isfinite(ratio) and ratio <= 1.10
              and bool(r.get("policy_success")))
        flips = r.get("flips") or []
        lines.append(
            f"| {r['policy']} | {r['hidden']} | {r.get('stage') or '-'} | "
            f"{r.get('expert_solves') or '-'} | {cm(r['policy_rms_cm'])} | "
            f"{cm(r['expert_rms_cm'])} | {cm(ratio)} | {'yes' if ok else 'no'} | "
            f"{r['policy_success']} | {r['expert_success']} | "
            f"{','.join(str(f) for f in flips) if any(flips) else '-'} | "
            f"{r.get('tube_exits', 0):.1f} |")
    return "\n".join(lines) + "\n"


def merge(runs: list[Path], into: Path, seeds: int = 5) -> list[dict[str, Any]]:
    """Rows of runs' shipped.json over into/shipped.json (by policy); rewrites both files."""
    f_json = into / "shipped.json"
    rows = {r["policy"]: r for r in json.loads(f_json.read_text())} if f_json.exists() else {}
    for d in runs:
        f = d / "shipped.json" if d.is_dir() else d
        if not f.exists():
            raise SystemExit(f"ilstudy merge: no {f}")
        for r in json.loads(f.read_text()):
            rows[r["policy"]] = r
    out = [rows[k] for k in sorted(rows)]
    into.mkdir(parents=True, exist_ok=True)
    f_json.write_text(json.dumps(out, indent=2) + "\n")
    (into / "shipped.md").write_text(shipped_table(out, seeds))
    return out
