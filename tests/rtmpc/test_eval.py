"""Lockstep evaluation: the NMPC expert in the policy's slot, policies through the CLI."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from hil import METRIC_KEYS
from hil.evaluate import fly
from protocol import REPO, ReferenceArtifact, load_reference, save_policy, save_reference
from rtmpc.cli import main
from rtmpc.evaluation import evaluate_expert, placeholder_policy


def head_reference(n: int = 241) -> ReferenceArtifact:
    """The first 1.2 s of the saccade: resting, spin-up, liftoff."""
    ref = load_reference(REPO / "references" / "saccade.npz")
    return ReferenceArtifact(name="saccade_head", dt=ref.dt, t=ref.t[:n], x=ref.x[:n],
                             u=ref.u[:n], segments=((0.6, 0.2 * (n - 1) / 40),), plane="xz")


@pytest.mark.timeout(300)
def test_expert_flies_liftoff_in_lockstep_and_samples_on_the_expert_grid(tmp_path: Path) -> None:
    ref = head_reference()
    m = evaluate_expert(ref, seeds=[3])
    assert set(METRIC_KEYS) <= set(m)
    assert m["controller"] == "expert" and m["rate_hz"] == pytest.approx(200.0)
    # one solve per 5 ms of trajectory (t = 0 .. duration); the diagonal climb (14 cm in the
    # segment, ~30 cm/s) followed to about a centimetre through the UKF and the delays
    assert abs(m["expert_solves"] - ref.t.size) <= 2
    assert m["expert_failures"] == 0
    assert m["rms_position_cm"] < 1.5
    assert m["runs"][0]["crash"] is None
    # a placeholder policy commanding u_ref(0) = 0 never lifts off: the samples show it
    f = fly(ref, policy=placeholder_policy(ref), seed=0, tube=False)
    t, x = f.tracking_samples(0.005, ref.duration)
    assert t[0] == 0.0 and np.allclose(np.diff(t), 0.005)
    # ... until TRACKING ended (touchdown detected on the ground after duration - 0.5 s)
    tt = f.result.column("t_traj")
    last = max(v for v, md in zip(tt, f.result.modes(), strict=True) if md.startswith("TRACK"))
    assert ref.duration - 0.5 < last < ref.duration
    assert t[-1] == pytest.approx(np.floor(last / 0.005 + 1e-6) * 0.005)
    assert x.shape == (t.size, 13) and np.max(x[:, 2]) < 0.002
    assert f.metrics["rms_position_cm"] > 3.0  # the climb it never made (to 0.85 s)


@pytest.mark.timeout(300)
def test_eval_cli_writes_the_design_metrics(tmp_path: Path) -> None:
    ref = load_reference(REPO / "references" / "saccade.npz")
    p = tmp_path / "saccade.npz"
    pol = placeholder_policy(ref)
    dxp = np.array(pol.dxp, dtype=float)
    dxp[2] = 0.05   # 5 cm in height (the placeholder's tube is 1 m / 1 m/s / 1 rad wide)
    save_policy(p, dataclasses.replace(pol, dxp=dxp))
    out = tmp_path / "eval"
    rc = main(["eval", str(p), "--seeds", "1", "--out", str(out)])
    m = json.loads((out / "metrics.json").read_text())
    assert set(METRIC_KEYS) <= set(m) and m["repeats"] == 1 and len(m["runs"]) == 1
    assert m["controller"] == "nn" and m["hidden"] == 8
    # the placeholder stays on the ground as the reference climbs 15 cm: the tube monitor sees
    # it leave the tube in height (until a robot lifts off, only its height and climb are
    # checked) and the fallback takes over; the saccade's traverse is missed
    assert m["tube_exits"] >= 1 and m["fallback_engaged"] is True
    # handed over in the climb, it lands before the maneuver segment: no error over it
    assert m["success"] is False and np.isnan(m["rms_position_cm"])
    assert rc in (0, 1)


def test_eval_cli_rejects_bad_arguments(tmp_path: Path) -> None:
    assert main(["eval"]) == 2
    ref = head_reference()
    save_reference(tmp_path / "r.npz", ref)
    assert main(["eval", "x.npz", "--expert", str(tmp_path / "r.npz")]) == 2
    assert main(["eval", "--expert", str(tmp_path / "r.npz"), "--seeds", "0"]) == 2


def test_eval_cli_ancillary_needs_a_policy_and_a_demonstration(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str],
                                                              ) -> None:
    ref = head_reference()
    save_reference(tmp_path / "r.npz", ref)
    assert main(["eval", "--expert", str(tmp_path / "r.npz"), "--ancillary",
                 str(tmp_path)]) == 2
    assert "give POLICY" in capsys.readouterr().out
    p = tmp_path / "saccade.npz"
    save_policy(p, placeholder_policy(ref))
    assert main(["eval", str(p), "--ancillary", str(tmp_path / "nowhere")]) == 2
    assert "demo.npz not found" in capsys.readouterr().out
