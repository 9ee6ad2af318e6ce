"""Golden test: the saccade's reference and a short fixed-seed tube are reproducible.

tests/golden/saccade.json holds the reference's array hash and summary figures and the tube
half-widths of a short run (first GOLDEN_DURATION s of the saccade: takeoff and the start of
the lateral move; GOLDEN_ROLLOUTS rollouts; seed GOLDEN_SEED). Regenerate it, after an
intended change of the planner, the NMPC or the tube settings, with

    .venv/bin/python tests/rtmpc/test_golden_saccade.py --regenerate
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

from protocol import REPO, ReferenceArtifact, load_reference
from robot_model import load_robot_params
from rtmpc.expert import (
    TubeResult,
    build_tube,
    find_tube_runs,
    load_nmpc_config,
    load_tube_config,
    load_tube_run,
    save_tube_run,
)
from rtmpc.problem import default_sets
from rtmpc.reference import plan_named
from rtmpc.workspace import SerialExecutor

GOLDEN = REPO / "tests" / "golden" / "saccade.json"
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


def run_short_tube(ref: ReferenceArtifact) -> TubeResult:
    params = load_robot_params()
    tcfg = replace(load_tube_config(), seed=GOLDEN_SEED)
    return build_tube(load_nmpc_config(), tcfg, params, ref, SerialExecutor(),
                      sets=default_sets(params), duration=GOLDEN_DURATION,
                      rollouts=GOLDEN_ROLLOUTS)


def tube_figures(res: TubeResult) -> dict[str, Any]:
    return {"dxp": res.dxp.tolist(), "du": res.du.tolist(),
            "per_rollout_dxp": res.per_rollout_dxp.tolist(),
            "nominal_final": res.nominal.x_final.tolist(),
            "violations": len(res.violations) + len(res.nominal_violations),
            "solver_failures": res.solver_failures}


def golden_now() -> dict[str, Any]:
    ref = load_reference(REPO / "references" / "saccade.npz")
    return {"reference_sha256": reference_hash(ref), "reference": reference_summary(ref),
            "tube": {"duration": GOLDEN_DURATION, "rollouts": GOLDEN_ROLLOUTS,
                     "seed": GOLDEN_SEED, **tube_figures(run_short_tube(ref))}}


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
def test_short_fixed_seed_tube_is_reproducible(golden: dict[str, Any], tmp_path: Path) -> None:
    g = golden["tube"]
    assert (g["duration"], g["rollouts"], g["seed"]) == (GOLDEN_DURATION, GOLDEN_ROLLOUTS,
                                                         GOLDEN_SEED)
    ref = load_reference(REPO / "references" / "saccade.npz")
    res = run_short_tube(ref)
    now = tube_figures(res)
    assert now["violations"] == g["violations"] == 0
    assert now["solver_failures"] == g["solver_failures"] == 0
    np.testing.assert_allclose(now["nominal_final"], g["nominal_final"], rtol=RTOL,
                               atol=1e-9)
    np.testing.assert_allclose(now["per_rollout_dxp"], g["per_rollout_dxp"], rtol=RTOL,
                               atol=1e-9)
    np.testing.assert_allclose(now["dxp"], g["dxp"], rtol=RTOL, atol=1e-9)
    np.testing.assert_allclose(now["du"], g["du"], rtol=RTOL, atol=1e-12)
    # a real tube: nonzero in position and velocity, a few centimetres at most
    assert min(now["dxp"][:6]) > 0 and max(now["dxp"][:3]) < 0.05
    # the run folder the imitation-learning stage reads back holds the same tube
    folder = tmp_path / f"tube-saccade-abc123-s{GOLDEN_SEED}"
    save_tube_run(folder, res, ref, seed=GOLDEN_SEED, config_hash="abc123")
    assert find_tube_runs("saccade", tmp_path, seed=GOLDEN_SEED) == [folder]
    assert find_tube_runs("saccade", tmp_path, seed=GOLDEN_SEED + 1) == []
    assert find_tube_runs("flip", tmp_path) == []
    run = load_tube_run(folder)
    assert (run.trajectory, run.seed, run.config_hash, run.rollouts) == (
        "saccade", GOLDEN_SEED, "abc123", GOLDEN_ROLLOUTS)
    np.testing.assert_array_equal(run.dxp, res.dxp)
    np.testing.assert_array_equal(run.x_mpc, res.nominal.x_mpc)
    np.testing.assert_array_equal(run.u_mpc, res.nominal.u_mpc)
    np.testing.assert_array_equal(run.xp_mpc, res.xp_nominal)
    np.testing.assert_array_equal(run.ref_x, ref.x)
    assert run.K.shape == (res.nominal.t.size, 3, 13) and run.violations == []


if __name__ == "__main__":
    if "--regenerate" not in sys.argv:
        raise SystemExit("usage: test_golden_saccade.py --regenerate")
    GOLDEN.parent.mkdir(parents=True, exist_ok=True)
    GOLDEN.write_text(json.dumps(golden_now(), indent=1) + "\n")
    print(f"wrote {GOLDEN}")
