"""Bounded fuzz pass (hypothesis) over every decoder: only the typed error may escape.

The targets and their seeds are those of bench/fuzz_decoders.py, which runs the long,
coverage-guided atheris campaign by command.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import REPO

_spec = importlib.util.spec_from_file_location("fuzz_decoders", REPO / "bench" /
                                               "fuzz_decoders.py")
assert _spec is not None and _spec.loader is not None
fuzz = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("fuzz_decoders", fuzz)  # dataclasses look their module up there
_spec.loader.exec_module(fuzz)

TARGETS = fuzz.targets()
SEEDS = {name: t.seeds() for name, t in TARGETS.items()}
# config loaders go through a file: fewer examples keep the pass fast
EXAMPLES = {"robot_config": 120, "actuators_config": 120, "reference": 150, "policy": 150,
            "flight_log": 200, "scenario": 120}


def test_every_decoder_is_a_target() -> None:
    assert set(TARGETS) == {"vicon", "dac_command", "dac_sync", "control_request",
                            "control_reply", "reference", "policy", "robot_config",
                            "actuators_config", "flight_log", "emulator_control", "scenario"}


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_seeds_are_valid(name: str) -> None:
    """Every seed decodes (so mutations start from inside the valid set)."""
    for seed in SEEDS[name]:
        result = TARGETS[name].run(seed)  # raises on an invalid seed
        if name == "control_request":
            assert result is None  # decoded, and fresh for the replay guard
        elif name == "emulator_control":
            assert result["ok"] is True  # type: ignore[index]
        else:
            assert result is not None


def _mutated(seed: bytes, data: st.DataObject) -> bytes:
    """Byte flips, insertions, deletions and truncation of a valid input."""
    blob = bytearray(seed)
    for _ in range(data.draw(st.integers(1, 6), label="edits")):
        op = data.draw(st.sampled_from(["set", "insert", "delete", "truncate", "dup"]))
        i = data.draw(st.integers(0, max(len(blob) - 1, 0)))
        if op == "set" and blob:
            blob[i] = data.draw(st.integers(0, 255))
        elif op == "insert":
            blob[i:i] = data.draw(st.binary(min_size=1, max_size=8))
        elif op == "delete" and blob:
            del blob[i:i + data.draw(st.integers(1, 8))]
        elif op == "truncate":
            del blob[i:]
        elif op == "dup":
            blob[i:i] = blob[i:i + data.draw(st.integers(1, 16))]
    return bytes(blob)


def _run(name: str, blob: bytes) -> None:
    t = TARGETS[name]
    try:
        t.run(blob)
    except t.allowed:
        pass


def _check(name: str, data: st.DataObject) -> None:
    t = TARGETS[name]
    if data.draw(st.booleans(), label="from seed"):
        blob = _mutated(data.draw(st.sampled_from(SEEDS[name])), data)
    else:
        blob = data.draw(st.binary(max_size=min(t.max_len, 600)))
    _run(name, blob)


def _make(name: str) -> Callable[[], None]:
    @settings(max_examples=EXAMPLES.get(name, 400), deadline=None, derandomize=True,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(data=st.data())
    def run(data: st.DataObject) -> None:
        _check(name, data)
    return run


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_only_the_typed_error_escapes(name: str) -> None:
    _make(name)()


def test_atheris_harness_runs_and_reports(tmp_path: Path) -> None:
    """The long campaign's command works end to end (one short target, one second)."""
    out = tmp_path / "fuzz.md"
    proc = subprocess.run(
        [sys.executable, str(REPO / "bench" / "fuzz_decoders.py"), "--seconds", "1",
         "--targets", "dac_sync", "--out", str(out), "--work", str(tmp_path / "work")],
        cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    text = out.read_text()
    assert "python bench/fuzz_decoders.py --seconds 1 --targets dac_sync" in text
    row = next(line for line in text.splitlines() if line.startswith("| dac_sync |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert int(cells[2]) > 100  # executions
    assert cells[5] == "0"  # failures
