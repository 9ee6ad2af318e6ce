"""`rtmpc export-c`: the exported C policy against the NumPy runtime, and flown.

The 8-neuron saccade policy is exported with a recorded lockstep flight; the host harness
(host C compiler, always run) must reproduce the runtime's outputs within the stated bounds
(float32: 1e-5 relative to each output's peak; q15: 1e-2 of the output std), both variants
must fly the saccade in the server's policy slot (through ctypes) as the NumPy runtime does,
and, where the cross tools are installed, `make check` runs the Cortex-M4F and Cortex-M0
builds under QEMU and counts their instructions.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from flight_server.control import CPolicy
from hil.evaluate import fly
from protocol import load_policy, load_reference
from rtmpc.cli import main as rtmpc_main
from rtmpc.embedded import Exported, export_c, quantize, read_flight_bin

REPO = Path(__file__).resolve().parents[2]
POLICY = REPO / "policies" / "saccade_h8.npz"


@pytest.fixture(scope="module")
def export(tmp_path_factory: pytest.TempPathFactory) -> Exported:
    out = tmp_path_factory.mktemp("export") / "saccade_h8"
    return export_c(load_policy(POLICY), load_reference(REPO / "references" / "saccade.npz"),
                    out)


@pytest.fixture(scope="module")
def exported(export: Exported) -> Path:
    return export.out


def test_command_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert rtmpc_main(["export-c", str(tmp_path / "none.npz"), "--out", str(tmp_path)]) == 2
    ref = REPO / "references" / "flip.npz"
    assert rtmpc_main(["export-c", str(POLICY), "--out", str(tmp_path), "--reference",
                       str(ref)]) == 2
    assert "is not policy 'saccade'" in capsys.readouterr().out


def _lines(path: Path) -> dict[str, dict]:
    return {(d := json.loads(line))["variant"]: d for line in path.read_text().splitlines()}


def test_host_harness_matches_the_runtime(exported: Path) -> None:
    rows = read_flight_bin(exported / "flight.bin")
    assert rows.shape[1] == 20 and rows.shape[0] > 3000  # a whole saccade at 1 kHz
    subprocess.run(["make", "-s", "-C", str(exported), "check-host"], check=True, timeout=120,
                   stdout=subprocess.DEVNULL)
    res = _lines(exported / "build" / "host.json")
    assert res["f32"]["samples"] == rows.shape[0]
    assert res["f32"]["max_rel_err"] <= 1e-5
    assert res["f32"]["max_rel_err_omega_nn"] <= 1e-5
    assert res["q15"]["max_abs_err"] <= 1e-2
    assert res["q15"]["max_abs_err_omega_nn_rad_s"] <= 1e-5


def test_both_variants_fly_the_saccade(export: Exported) -> None:
    subprocess.run(["make", "-s", "-C", str(export.out), "lib"], check=True, timeout=120)
    lib = export.out / "build" / "host" / "libpolicy.so"
    art = load_policy(POLICY)
    ref = load_reference(REPO / "references" / "saccade.npz")
    numpy_flight = export.metrics  # the NumPy runtime's flight, seed 0, as recorded
    for variant in ("f32", "q15"):
        c = CPolicy(lib, art, variant)
        m = fly(ref, policy=art, controller=lambda core, c=c: c, seed=0).metrics
        assert m["success"], variant
        assert m["tube_exits"] == 0, variant
        assert abs(m["rms_position_cm"] - numpy_flight["rms_position_cm"]) < 0.05, variant


def test_cortex_m_builds_under_qemu(exported: Path) -> None:
    missing = [t for t in ("arm-none-eabi-gcc", "qemu-system-arm") if shutil.which(t) is None]
    if missing:
        pytest.skip(f"{', '.join(missing)} not installed (make firmware-tools)")
    res = subprocess.run(["make", "-s", "-C", str(exported), "check"], check=True,
                         timeout=300, capture_output=True, text=True)
    report = json.loads(res.stdout.strip().splitlines()[-1])
    assert report["hidden"] == 8
    assert report["max_rel_err_float32"] <= 1e-5
    assert report["max_abs_err_fixed"] <= 1e-2
    for key in ("instructions_per_update_m4", "instructions_per_update_m0",
                "instructions_per_update_m4_q15", "instructions_per_update_m0_f32"):
        assert report[key] > report["cost_model_n2_17n"], key
    # no FPU: the float32 build of a Cortex-M0 emulates every operation
    assert report["instructions_per_update_m0_f32"] > 5 * report["instructions_per_update_m0"]


def test_fixed_point_formats() -> None:
    art = load_policy(POLICY)
    fx = quantize(art)
    l1, l2, l3 = fx.layers
    assert l1.w.dtype == np.int32 and l2.w.dtype == np.int16 and l3.w.dtype == np.int16
    # every row uses its significand's range: the largest |w| takes the top bit
    assert np.all(np.max(np.abs(l2.w.astype(int)), axis=1) >= 2**14)
    assert fx.tanh[0] == 0 and fx.tanh[-1] == 32767 and np.all(np.diff(fx.tanh) >= 0)
    assert fx.dt_us == 5000
    with pytest.raises(ValueError, match="tanh"):
        quantize(dataclasses.replace(art, activation="relu"))
