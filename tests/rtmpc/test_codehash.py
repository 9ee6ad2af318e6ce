"""Run-folder hashes key on code: an edit to a stage's packages changes its digest."""

from __future__ import annotations

from pathlib import Path

import pytest

from rtmpc.workspace.codehash import BC_CODE, EXPERT_CODE, TRAIN_CODE, code_digest


def _tree(root: Path) -> None:
    (root / "pkg" / "sub").mkdir(parents=True)
    (root / "pkg" / "a.py").write_text("X = 1\n")
    (root / "pkg" / "sub" / "b.py").write_text("Y = 2\n")
    (root / "other").mkdir()
    (root / "other" / "c.py").write_text("Z = 3\n")


def test_an_edit_below_a_path_changes_the_digest_and_nothing_else_does(tmp_path: Path) -> None:
    _tree(tmp_path)
    d0 = code_digest(("pkg",), tmp_path)
    code_digest.cache_clear()
    assert code_digest(("pkg",), tmp_path) == d0              # deterministic
    (tmp_path / "other" / "c.py").write_text("Z = 4\n")      # outside the stage's paths
    (tmp_path / "pkg" / "notes.txt").write_text("not code")
    code_digest.cache_clear()
    assert code_digest(("pkg",), tmp_path) == d0
    (tmp_path / "pkg" / "sub" / "b.py").write_text("Y = 3\n")
    code_digest.cache_clear()
    d1 = code_digest(("pkg",), tmp_path)
    assert d1 != d0
    (tmp_path / "pkg" / "sub" / "b.py").rename(tmp_path / "pkg" / "b2.py")  # a move counts
    code_digest.cache_clear()
    assert code_digest(("pkg",), tmp_path) not in (d0, d1)
    with pytest.raises(FileNotFoundError, match="nowhere"):
        code_digest(("nowhere",), tmp_path)


def test_the_stages_name_existing_packages_nested_as_they_depend() -> None:
    assert set(EXPERT_CODE) < set(BC_CODE)
    for paths in (EXPERT_CODE, BC_CODE, TRAIN_CODE):
        assert len(code_digest(paths)) == 64


def test_a_run_folder_hash_follows_its_stage_code(monkeypatch: pytest.MonkeyPatch) -> None:
    """config_hash mixes in the digest of the stage's packages: other code, other folder."""
    from rtmpc.expert import tube_digest
    from rtmpc.workspace import runs
    from tests.rtmpc.test_chain import head_reference

    ref = head_reference()
    seen: list[tuple[str, ...]] = []
    real = runs.code_digest

    def spy(code: tuple[str, ...]) -> str:
        seen.append(code)
        return real(code)

    monkeypatch.setattr(runs, "code_digest", spy)
    before = tube_digest(ref, 2, 0, None)
    assert seen == [EXPERT_CODE]                      # the tube keys on the expert's code
    monkeypatch.setattr(runs, "code_digest", lambda code: "edited" + real(code))
    assert tube_digest(ref, 2, 0, None) != before
    assert runs.config_hash(ref, {}) != runs.config_hash(ref, {}, EXPERT_CODE)
