"""The shipped-policy table: the issue's 10 % criterion as the table states it."""

from __future__ import annotations

import math
from pathlib import Path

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


def test_merge_replaces_the_rows_of_the_policies_flown_again(tmp_path: Path) -> None:
    import json

    import pytest

    from rtmpc.ilstudy import merge

    into, run = tmp_path / "docs", tmp_path / "run"
    into.mkdir()
    run.mkdir()
    (into / "shipped.json").write_text(json.dumps([row("a", 2.0, 1.0, True),
                                                   row("b", 1.0, 1.0, True)]))
    (run / "shipped.json").write_text(json.dumps([row("a", 1.02, 1.0, True),
                                                  row("c", 3.0, 1.0, False)]))
    out = merge([run], into)
    assert [r["policy"] for r in out] == ["a", "b", "c"]
    assert out[0]["policy_rms_cm"] == 1.02 and out[1]["policy_rms_cm"] == 1.0
    assert json.loads((into / "shipped.json").read_text()) == out
    md = (into / "shipped.md").read_text()
    assert "| 1.02 | yes |" in md and "| 3.00 | no |" in md
    with pytest.raises(SystemExit):
        merge([tmp_path / "missing"], into)
