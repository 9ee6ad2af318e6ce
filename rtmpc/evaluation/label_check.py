"""How far the tangential predictor is from the NMPC it linearises, against the perturbation.

    python -m rtmpc.label_check DEMO_DIR TUBE_DIR [--steps N] [--scales 0.1 0.3 1] [--bin 0.5]

One state per demonstration step is drawn in the tube (rtmpc.augment.sample_tube_states, seed
0) and scaled towards the demonstration's state by each factor s; the NMPC is solved at those
states in order (rtmpc.dagger.relabel, warm starts chained along them) and compared with the
label the augmentation gives the same state, clip(u_mpc + K (x - x_mpc), U_mpc). Printed per
time bin: the RMS of NMPC - label ("error") and of NMPC - u_mpc (the feedback itself), in the
scaled input [F / m g, tau_x / (m g l_x), tau_y / (m g l_y)]. An error that grows as s^2 says K
is the NMPC's derivative and the NMPC is curved; one that grows as s says K is wrong.
DEMO_DIR: runs/expert-NAME-<hash>-s<seed>/ (demo.npz); TUBE_DIR: runs/tube-NAME-<hash>-s<seed>/.
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path
from typing import Any

import numpy as np

from protocol import ReferenceArtifact
from rtmpc.imitation import sample_tube_states


def compare(nmpc: Any, ref: ReferenceArtifact, t: np.ndarray, x_mpc: np.ndarray,
            u_mpc: np.ndarray, K: np.ndarray, dx: np.ndarray, scales: list[float],
            u_set: tuple[np.ndarray, np.ndarray], u_scale: np.ndarray,
            seed: int = 0) -> dict[float, dict[str, np.ndarray]]:
    """Per scale s: {"error": NMPC - label (T, 3), "feedback": NMPC - u_mpc (T, 3), "ok" (T,)}
    in scaled input units, at x_mpc + s (x_draw - x_mpc) (quaternion renormalised); t (T,),
    x_mpc (T, 13), u_mpc (T, 3), K (T, 3, 13) (NaN rows: no feedback), dx (13,)."""
    from rtmpc.evaluation.ancillary import AncillaryController
    from rtmpc.imitation import relabel

    law = AncillaryController(t, x_mpc, u_mpc, K, u_set, u_scale)  # the label of a state
    draw = sample_tube_states(x_mpc, dx, 1, np.random.default_rng(seed))[:, 0, :] - x_mpc
    out: dict[float, dict[str, np.ndarray]] = {}
    for s in scales:
        x = x_mpc + s * draw
        x[:, 6:10] /= np.linalg.norm(x[:, 6:10], axis=1, keepdims=True)
        lab = relabel(nmpc, ref, t, x)
        label = np.array([law(xk[0:3], xk[3:6], xk[6:10], xk[10:13], float(tk))
                          for tk, xk in zip(t, x, strict=True)])
        out[s] = {"error": (lab.u - label) / u_scale, "feedback": (lab.u - u_mpc) / u_scale,
                  "ok": lab.ok}
    return out


def rms_by_bin(t: np.ndarray, e: np.ndarray, width: float) -> list[tuple[float, float,
                                                                         np.ndarray]]:
    """[(t0, t1, RMS (3,))] of e (T, 3) over consecutive bins of `width` s of t (T,)."""
    edges = np.arange(t[0], t[-1] + width, width)
    rows = []
    for a, b in itertools.pairwise(edges):
        m = (t >= a) & (t < b)
        if m.any():
            rows.append((float(a), float(b), np.sqrt(np.mean(e[m] ** 2, axis=0))))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rtmpc.label_check",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("demo", type=Path, help="expert demonstration folder (demo.npz)")
    ap.add_argument("tube", type=Path, help="tube folder (tube.npz)")
    ap.add_argument("--steps", type=int, default=480, help="demonstration steps (from 0)")
    ap.add_argument("--scales", type=float, nargs="+", default=[0.1, 0.3, 1.0])
    ap.add_argument("--bin", type=float, default=0.5, help="s per row")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    ns = ap.parse_args(argv)
    for f in (ns.demo / "demo.npz", ns.tube / "tube.npz"):
        if not f.exists():
            ap.error(f"{f} not found")
    if ns.steps < 2 or ns.bin <= 0 or any(s <= 0 for s in ns.scales):
        ap.error("--steps >= 2, --bin > 0, --scales > 0")

    from robot_model import load_robot_params
    from rtmpc.expert import Nmpc, input_scale, load_nmpc_config
    from rtmpc.problem import default_sets
    from rtmpc.reference import resolve_reference

    name = json.loads((ns.tube / "tube.json").read_text())["trajectory"]
    ref = resolve_reference(name)
    params = load_robot_params()
    sets = default_sets(params)
    u_set = (sets.u_mpc.G, sets.u_mpc.h)
    nmpc = Nmpc(load_nmpc_config(), params, u_set)
    with np.load(ns.demo / "demo.npz") as z, np.load(ns.tube / "tube.npz") as tz:
        n = min(ns.steps, z["t"].size)
        t, x, u, K, dx = z["t"][:n], z["x_mpc"][:n], z["u_mpc"][:n], z["K"][:n], tz["dx"]
    res = compare(nmpc, ref, t, x, u, K, dx, ns.scales, u_set, input_scale(params))
    rows: list[dict[str, Any]] = []
    print(f"{name}: NMPC against the tangential predictor, {n} steps, scaled input units")
    print("| s | t (s) | error F | error tau_x | error tau_y | feedback F | feedback tau_x "
          "| feedback tau_y | solves ok |")
    print("|---|---|---|---|---|---|---|---|---|")
    for s, r in res.items():
        for (a, b, e), (_, _, f) in zip(rms_by_bin(t, r["error"], ns.bin),
                                        rms_by_bin(t, r["feedback"], ns.bin), strict=True):
            m = (t >= a) & (t < b)
            ok = float(np.mean(r["ok"][m]))
            rows.append({"scale": s, "t0": a, "t1": b, "error": e.tolist(),
                         "feedback": f.tolist(), "ok": ok})
            print(f"| {s:g} | {a:.1f}-{b:.1f} | " + " | ".join(f"{v:.4f}" for v in e) + " | "
                  + " | ".join(f"{v:.4f}" for v in f) + f" | {100 * ok:.0f} % |")
    if ns.json is not None:
        ns.json.write_text(json.dumps({"trajectory": name, "steps": n, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
