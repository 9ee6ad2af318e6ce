"""The shipped-policy table: the issue's 10 % criterion as the table states it."""

from __future__ import annotations

import math

from rtmpc.ilstudy import shipped_table


def row(policy: str, p: float, e: float, success: bool, flips: list[int] | None = None) -> dict:
    return {"policy": policy, "trajectory": policy, "hidden": 128, "policy_rms_cm": p,
            "expert_rms_cm": e, "ratio": p / e, "policy_success": success,
            "expert_success": True, "flips": flips or [0, 0], "tube_exits": 0.5,
            "stage": "dagger 2", "expert_solves": 2000}


def test_table_marks_the_ten_percent_criterion() -> None:
    md = shipped_table([row("a", 1.05, 1.0, True), row("b", 1.2, 1.0, True),
                        row("c", 1.0, 1.0, False, [1, 0]), row("d", math.nan, 1.0, False)], 2)
    lines = {ln.split("|")[1].strip(): ln for ln in md.splitlines() if ln.startswith("| ")}
    assert "| 1.05 | yes |" in lines["a"]
    assert "| 1.20 | no |" in lines["b"]
    assert "| 1.00 | no |" in lines["c"] and "| 1,0 |" in lines["c"]
    assert "| - | 1.00 | - | no |" in lines["d"]
    assert "2 seeds (0..1)" in md
