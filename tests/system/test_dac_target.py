"""Loopback integration: a whole saccade flown through the DAC target firmware.

The real `flight-server` and `plant-emulator --dac-target auto` (which builds
firmware/dac_target and starts its POSIX build): the server's commands go to the C target,
the target sends the syncs to the server and its amplitude reports to the emulator, whose
actuators take them in place of its own DAC. Judged on function: the flight succeeds, every
cycle the target started was reported to both sides, nothing was lost on the way, and its
watchdog never tripped but where the server's commands did stop for the watchdog's timeout
(a tick gap of the server of 50 ms, which a busy host causes now and then: the trip is then
the watchdog doing its job, and the flight log shows the gap).
"""

from __future__ import annotations

import itertools
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.live import FlightSpec, fly, read_summary
from hil.run import evaluate, load_library_reference
from hil.runconfig import dumps_toml
from plant_emulator import load_scenario
from protocol import REPO, read_flight_log

pytestmark = pytest.mark.integration
TIMEOUT = load_scenario("nominal").dac.watchdog_timeout  # s, the target's (the scenario's)
PERIOD = 1.0 / 330.0


def unexplained_trips(trips: list[dict[str, Any]], ticks: np.ndarray) -> list[float]:
    """Host times (s) of the watchdog trips no command gap explains: a trip at the cycle
    start t follows a last command in [t - TIMEOUT - PERIOD, t - TIMEOUT) (1 ms either side
    for the send); ticks: the server's tick times (s), one command each."""
    gaps = [(a, b) for a, b in itertools.pairwise(ticks) if b - a > TIMEOUT]
    return [tr["t"] for tr in trips
            if not any(tr["t"] - TIMEOUT - PERIOD - 1e-3 <= a <= tr["t"] - TIMEOUT + 1e-3
                       and b >= tr["t"] - 1e-3 for a, b in gaps)]


@pytest.mark.timeout(90)
def test_saccade_through_the_dac_target(tmp_path: Path) -> None:
    ref = load_library_reference("saccade")
    outcome = fly(FlightSpec("saccade", controller="nn", seed=1, dac_target="auto"),
                  tmp_path / "run", ref.duration)
    m, _, _ = evaluate(outcome, ref)
    assert outcome.error is None and outcome.final_mode.startswith("LANDED")
    assert m["success"] and m["tube_exits"] == 0
    s = read_summary(outcome.files.summary)
    assert s is not None and s["crash"] is None
    assert s["commands_received"] == 0  # the emulator's own DAC took no command
    tgt = s["dac_target"]
    c = tgt["counters"]
    assert tgt["process"]["returncode"] == 0 and tgt["error"] is None
    assert c["kills"] == 0 and c["bad"] == {}
    ticks = read_flight_log(outcome.files.flight_log).ticks["t"]
    assert c["watchdog"] == s["watchdog"]["trips"] == len(s["watchdog"]["events"])
    assert unexplained_trips(s["watchdog"]["events"], ticks) == []
    port = c["port"]
    assert port["send_errors"] == 0
    assert c["cycles"] == port["syncs_sent"] == port["amplitudes_sent"] > 330 * 5
    assert tgt["reports_received"] == tgt["received"] == port["amplitudes_sent"]
    assert tgt["applied"] + tgt["queued"] == tgt["received"]  # queued: sent as it stopped
    assert tgt["stale"] == tgt["gaps"] == tgt["bad"] == 0
    assert tgt["clock"] == "epoch" and tgt["epoch"] == port["epoch"]
    # latched: a command for every cycle of the trajectory at least, bar a few missed
    assert c["applied"] > ref.duration / PERIOD and c["missed"] < 0.05 * c["applied"]
    assert s["dac"]["source"] == "dac_target" and s["dac"]["applied"] == c["applied"]


@pytest.mark.timeout(90)
def test_saccade_through_the_dac_target_on_an_authenticated_link(tmp_path: Path) -> None:
    """The same flight with [dac_link] set: the emulator hands the target the key, the target
    checks every command's tag, session and order and seals its syncs, the server checks
    those. Nothing is rejected on either side and the flight succeeds."""
    base = tmp_path / "base.toml"
    doc = tomllib.loads((REPO / "configs" / "emulator.toml").read_text())
    doc["paths"] = {k: str((REPO / "configs" / v).resolve()) for k, v in doc["paths"].items()}
    doc["dac_link"] = {"secret": "dac-link-loopback-0123456789"}
    base.write_text(dumps_toml(doc, "emulator.toml with a [dac_link] key"))
    ref = load_library_reference("saccade")
    outcome = fly(FlightSpec("saccade", controller="nn", seed=1, dac_target="auto",
                             base_config=base), tmp_path / "run", ref.duration)
    m, _, _ = evaluate(outcome, ref)
    assert outcome.error is None and outcome.final_mode.startswith("LANDED")
    assert m["success"] and m["tube_exits"] == 0
    s = read_summary(outcome.files.summary)
    assert s is not None and s["crash"] is None
    c = s["dac_target"]["counters"]
    assert c["bad"] == {} and c["applied"] > ref.duration / PERIOD
    counters = read_flight_log(outcome.files.flight_log).status[-1]["counters"]
    assert counters["dac_auth_rejected"] == 0 and counters["dac_replayed"] == 0

