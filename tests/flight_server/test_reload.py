"""`reload`: the server reads its references and policies again without a restart, only on
the ground and disarmed, and keeps the library it had when a file cannot be read."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flight_server.core import FlightCore, Mode, build_core
from flight_server.shell import FlightService, ServiceConfig
from hil import synthetic_policy
from protocol import REPO, load_reference, save_policy, save_reference
from tests.support.netconfig import write_service_config

CONFIGS = REPO / "configs"


def _library(tmp_path: Path) -> tuple[Path, Path, Path]:
    """A server config whose library is tmp_path/refs and tmp_path/pols (saccade only)."""
    refs, pols = tmp_path / "refs", tmp_path / "pols"
    ref = load_reference(REPO / "references" / "saccade.npz")
    save_reference(refs / "saccade.npz", ref)
    save_policy(pols / "saccade.npz", synthetic_policy(ref, np.random.default_rng(1), hidden=8))
    cfg = tmp_path / "server.toml"
    cfg.write_text("[paths]\n" + "".join(
        f'{k} = "{CONFIGS / v}"\n' for k, v in (("robot", "robot.toml"),
                                                  ("actuators", "actuators.toml"),
                                                  ("estimator", "estimator.toml"),
                                                  ("controller", "controller.toml")))
        + f'references = "{refs}"\npolicies = "{pols}"\n')
    return cfg, refs, pols


def _reload(core: FlightCore, now: float = 1.0) -> tuple[bool, dict | str]:
    assert core.sources is not None
    refs, pols = core.sources.load()
    return core.reload(refs, pols, now)


def test_reload_adds_changes_and_removes_trajectories(tmp_path: Path) -> None:
    cfg, refs, pols = _library(tmp_path)
    core = build_core(cfg, compiled=False)
    assert set(core.references) == {"saccade"}
    circle = load_reference(REPO / "references" / "circle.npz")
    save_reference(refs / "circle.npz", circle)
    save_policy(pols / "circle.npz", synthetic_policy(circle, np.random.default_rng(2),
                                                      hidden=8))
    new = synthetic_policy(core.references["saccade"], np.random.default_rng(3), hidden=8)
    save_policy(pols / "saccade.npz", new)
    ok, res = _reload(core)
    assert ok and isinstance(res, dict)
    assert res["added"] == ["circle"] and res["changed"] == ["saccade"] and not res["removed"]
    assert core.flyable("nn") == {"saccade", "circle"}
    assert core.library.refusal(("circle",), core.flyable("nn")) is None
    np.testing.assert_array_equal(core._runtimes["saccade"][2].weights[0], new.weights[0])
    assert core.events[-1]["event"] == "reload"
    (refs / "circle.npz").unlink()
    ok, res = _reload(core)
    assert ok and isinstance(res, dict)
    assert res["removed"] == ["circle"] and not res["changed"]
    assert core.flyable("baseline") == {"saccade"}
    assert core.flyable("nn") == {"saccade"}   # the policy without its reference is not flown


@pytest.mark.parametrize("cmd", ["arm", "takeoff"])
def test_reload_is_refused_unless_on_the_ground_and_disarmed(tmp_path: Path, cmd: str) -> None:
    from hil import Step, make_pair, run_lockstep
    cfg, refs, _ = _library(tmp_path)
    core, plant = make_pair(config=cfg, seed=0)
    run_lockstep(core, plant, [Step(0.3, "arm"), *([Step(0.8, "takeoff")]
                                                   if cmd == "takeoff" else [])], 2.0)
    assert core.modes.mode in ((Mode.ARMED,) if cmd == "arm" else (Mode.TAKEOFF, Mode.HOVER))
    save_reference(refs / "circle.npz", load_reference(REPO / "references" / "circle.npz"))
    before = core.references
    ok, why = _reload(core)
    assert not ok and "reload refused in mode" in str(why)
    assert core.references is before and "circle" not in core.references


def test_a_file_that_cannot_be_read_refuses_the_reload_and_keeps_the_library(
        tmp_path: Path) -> None:
    cfg, refs, _ = _library(tmp_path)
    svc_cfg = tmp_path / "svc.toml"
    write_service_config(svc_cfg, "reload-test-secret-0123456789")
    core = build_core(cfg, compiled=False)
    svc = FlightService(ServiceConfig.load(svc_cfg), core)
    (refs / "broken.npz").write_bytes(b"not an npz")
    ok, why = svc.handle_request("reload", {}, 1.0)
    assert not ok and "broken.npz" in str(why)
    assert set(core.references) == {"saccade"}
    (refs / "broken.npz").unlink()
    save_reference(refs / "circle.npz", load_reference(REPO / "references" / "circle.npz"))
    ok, res = svc.handle_request("reload", {}, 2.0)
    assert ok and isinstance(res, dict) and res["added"] == ["circle"]
    assert {t["name"] for t in core.request("list", {}, 3.0)[1]["trajectories"]} == {
        "saccade", "circle"}


def test_flightctl_reload_through_the_control_port(tmp_path: Path) -> None:
    """The real service on loopback: `flightctl reload` makes a new trajectory listable."""
    import json
    import time
    from typing import Any

    from tests.support.service_run import flightctl_run as run
    from tests.support.service_run import serve_while

    cfg, refs, _ = _library(tmp_path)
    svc_cfg = tmp_path / "svc.toml"
    write_service_config(svc_cfg, "reload-port-secret-0123456789")
    svc = FlightService(ServiceConfig.load(svc_cfg), build_core(cfg, compiled=False))
    results: dict[str, Any] = {}

    def operator() -> None:
        time.sleep(0.3)
        results["before"] = run(svc_cfg, "--json", "list")
        save_reference(refs / "circle.npz", load_reference(REPO / "references" / "circle.npz"))
        results["reload"] = run(svc_cfg, "reload")
        results["after"] = run(svc_cfg, "--json", "list")

    assert serve_while(svc, operator, 20.0) == 0
    names = [{x["name"] for x in json.loads(results[k][1])["trajectories"]}
             for k in ("before", "after")]
    assert names == [{"saccade"}, {"saccade", "circle"}]
    c, out, _ = results["reload"]
    assert c == 0 and out.startswith("ok: reload") and "circle" in out
