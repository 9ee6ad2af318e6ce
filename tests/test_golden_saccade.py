"""Golden test: the saccade's reference and a short fixed-seed tube are reproducible.

tests/golden/saccade.json holds the reference's array hash and summary figures and the tube
half-widths of a short run (first GOLDEN_DURATION s of the saccade: takeoff and the start of
the lateral move; GOLDEN_ROLLOUTS rollouts; seed GOLDEN_SEED). Regenerate it, after an
intended change of the planner, the NMPC or the tube settings, with

    .venv/bin/python tests/test_golden_saccade.py --regenerate
"""

from __future__ import annotations

import hashlib
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from protocol.artifacts import ReferenceArtifact, load_reference
from robot_model.params import load_robot_params
from rtmpc.executor import SerialExecutor
from rtmpc.nmpc import load_nmpc_config
from rtmpc.plan import plan_named
from rtmpc.sets import default_sets
from rtmpc.tube import build_tube, load_tube_config

REPO = Path(__file__).resolve().parent.parent
GOLDEN = Path(__file__).resolve().parent / "golden" / "saccade.json"
GOLDEN_DURATION = 2.3  # s: takeoff (0.3-1.8 s), hover, and the first 0.24 s of the move
GOLDEN_ROLLOUTS = 2
GOLDEN_SEED = 11
# ipopt (tol 1e-8) and the RK4 plant are deterministic on one build; across BLAS builds the
# iterates may differ in the last bits, far below this.
RTOL = 1e-6


def reference_hash(ref: ReferenceArtifact) -> str:
    h = hashlib.sha256()
    for a in (ref.t, ref.x, ref.u):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return h.hexdigest()


def reference_summary(ref: ReferenceArtifact) -> dict[str, Any]:
    speed = np.linalg.norm(ref.x[:, 3:6], axis=1)
    return {"duration": float(ref.duration), "samples": int(ref.t.size),
            "segments": [list(s) for s in ref.segments], "plane": ref.plane,
            "peak_speed": float(speed.max()),
            "lateral_span": float(np.ptp(ref.x[:, 0])), "max_height": float(ref.x[:, 2].max()),
            "end_offset": float(np.linalg.norm(ref.x[-1, 0:3] - ref.x[0, 0:3])),
            "thrust_max": float(ref.u[:, 0].max()),
            "tau_y_absmax": float(np.abs(ref.u[:, 2]).max())}


def short_tube(ref: ReferenceArtifact) -> dict[str, Any]:
    params = load_robot_params()
    tcfg = replace(load_tube_config(), seed=GOLDEN_SEED)
    res = build_tube(load_nmpc_config(), tcfg, params, ref, SerialExecutor(),
                     sets=default_sets(params), duration=GOLDEN_DURATION,
                     rollouts=GOLDEN_ROLLOUTS)
    return {"dxp": res.dxp.tolist(), "du": res.du.tolist(),
            "per_rollout_dxp": res.per_rollout_dxp.tolist(),
            "nominal_final": res.nominal.x_final.tolist(),
            "violations": len(res.violations) + len(res.nominal_violations),
            "solver_failures": res.solver_failures}


def golden_now() -> dict[str, Any]:
    ref = load_reference(REPO / "references" / "saccade.npz")
    return {"reference_sha256": reference_hash(ref), "reference": reference_summary(ref),
            "tube": {"duration": GOLDEN_DURATION, "rollouts": GOLDEN_ROLLOUTS,
                     "seed": GOLDEN_SEED, **short_tube(ref)}}


@pytest.fixture(scope="module")
def golden() -> dict[str, Any]:
    return json.loads(GOLDEN.read_text())


def test_planner_reproduces_the_shipped_saccade(golden: dict[str, Any]) -> None:
    shipped = load_reference(REPO / "references" / "saccade.npz")
    planned = plan_named("saccade").artifact
    assert planned.t.shape == shipped.t.shape
    np.testing.assert_allclose(planned.x, shipped.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(planned.u, shipped.u, rtol=0, atol=1e-12)
    assert reference_hash(shipped) == golden["reference_sha256"]
    s, g = reference_summary(planned), golden["reference"]
    assert s["samples"] == g["samples"] and s["plane"] == g["plane"]
    np.testing.assert_allclose(s["segments"], g["segments"], rtol=1e-12)
    for k in ("duration", "peak_speed", "lateral_span", "max_height", "thrust_max",
              "tau_y_absmax"):
        assert s[k] == pytest.approx(g[k], rel=1e-9), k
    assert s["end_offset"] == pytest.approx(g["end_offset"], abs=1e-9)
    # the paper's saccade: 30 cm lateral, peak about 124 cm/s, lands where it took off
    assert 0.29 < s["lateral_span"] < 0.31 and 1.1 < s["peak_speed"] < 1.4


@pytest.mark.slow
def test_short_fixed_seed_tube_is_reproducible(golden: dict[str, Any]) -> None:
    g = golden["tube"]
    assert (g["duration"], g["rollouts"], g["seed"]) == (GOLDEN_DURATION, GOLDEN_ROLLOUTS,
                                                         GOLDEN_SEED)
    now = short_tube(load_reference(REPO / "references" / "saccade.npz"))
    assert now["violations"] == g["violations"] == 0
    assert now["solver_failures"] == g["solver_failures"] == 0
    np.testing.assert_allclose(now["nominal_final"], g["nominal_final"], rtol=RTOL,
                               atol=1e-9)
    np.testing.assert_allclose(now["per_rollout_dxp"], g["per_rollout_dxp"], rtol=RTOL,
                               atol=1e-9)
    np.testing.assert_allclose(now["dxp"], g["dxp"], rtol=RTOL, atol=1e-9)
    np.testing.assert_allclose(now["du"], g["du"], rtol=RTOL, atol=1e-12)
    # a real tube: nonzero in position and velocity, sub-centimetre-ish for this short run
    assert min(now["dxp"][:6]) > 0 and max(now["dxp"][:3]) < 0.05


if __name__ == "__main__":
    if "--regenerate" not in sys.argv:
        raise SystemExit("usage: test_golden_saccade.py --regenerate")
    GOLDEN.parent.mkdir(parents=True, exist_ok=True)
    GOLDEN.write_text(json.dumps(golden_now(), indent=1) + "\n")
    print(f"wrote {GOLDEN}")
