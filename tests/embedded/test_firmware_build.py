"""The DAC target's microcontroller port compiles for its Cortex-M7 board (firmware/dac_target).

The build goes to a temporary folder (make's B variable), so the tree stays clean.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from protocol import REPO

SRC = REPO / "firmware" / "dac_target"


def test_the_board_port_compiles_for_cortex_m7(tmp_path: Path) -> None:
    if shutil.which("arm-none-eabi-gcc") is None:
        pytest.skip("arm-none-eabi-gcc not installed (make firmware-tools)")
    r = subprocess.run(["make", "-s", "-C", str(SRC), "mcu", f"B={tmp_path}"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    obj = tmp_path / "nucleo_f767zi.o"
    assert obj.stat().st_size > 0
    head = obj.read_bytes()[:20]
    assert head[:4] == b"\x7fELF" and head[18] == 40  # e_machine EM_ARM (40)
