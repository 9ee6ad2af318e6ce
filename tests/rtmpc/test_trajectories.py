"""The declarative trajectory library: every file loads; bad files are refused naming the key."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest

from protocol import ConfigError
from rtmpc.reference import (
    library_names,
    load_library_trajectory,
    load_trajectory,
    parse_trajectory,
)

PAPER = {"hover", "saccade", "repeated_saccade", "x_shape", "plus_shape", "figure8", "circle",
         "flip", "flips_10"}

BASE = {
    "kind": "smooth",
    "plane": "xz",
    "waypoints": [
        {"p": [0.0, 0.0, 0.0]},
        {"name": "a", "duration": 1.0, "p": [0.0, 0.0, 0.2], "stop": True},
        {"name": "b", "duration": 1.0, "p": [0.1, 0.0, 0.2], "stop": True},
        {"duration": 1.0, "p": [0.0, 0.0, 0.0]},
    ],
    "segments": [{"start": "a", "end": "b"}],
}


def _bad(mutate) -> str:
    data = copy.deepcopy(BASE)
    mutate(data)
    with pytest.raises(ConfigError) as exc:
        parse_trajectory(data, "t.toml", stem="t")
    return str(exc.value)


def test_library_holds_the_papers_trajectories() -> None:
    assert PAPER <= set(library_names())


@pytest.mark.parametrize("name", library_names())
def test_library_file_loads_and_rests_on_the_ground(name: str) -> None:
    spec = load_library_trajectory(name)
    assert spec.name == name
    first, last = spec.waypoints[0], spec.waypoints[-1]
    assert first.t == 0.0 and first.p[2] == 0.0 and first.stop
    assert last.p[2] == 0.0 and last.stop
    assert all(b.t > a.t for a, b in zip(spec.waypoints, spec.waypoints[1:], strict=False))
    if spec.kind == "flip":
        assert spec.flip_count >= 1 and spec.flip is not None
    else:
        assert spec.segments


def test_flip_counts() -> None:
    assert load_library_trajectory("flip").flip_count == 1
    assert load_library_trajectory("flips_10").flip_count == 10


def test_good_dict_parses_with_durations() -> None:
    spec = parse_trajectory(copy.deepcopy(BASE), "t.toml", stem="t")
    assert [w.t for w in spec.waypoints] == [0.0, 1.0, 2.0, 3.0]
    assert spec.segments[0].start == "a"


def test_missing_position_names_the_key() -> None:
    msg = _bad(lambda d: d["waypoints"][1].pop("p"))
    assert "waypoints[1].p" in msg and "missing" in msg


def test_bad_kind_names_the_key() -> None:
    assert "t.toml.kind" in _bad(lambda d: d.update(kind="loop"))


def test_unknown_key_is_named() -> None:
    assert "speeed" in _bad(lambda d: d["waypoints"][1].update(speeed=1.0))


def test_first_waypoint_must_be_on_the_ground() -> None:
    msg = _bad(lambda d: d["waypoints"][0].update(p=[0.0, 0.0, 0.1]))
    assert "waypoints[0].p" in msg and "ground" in msg


def test_times_must_increase() -> None:
    def back_in_time(d: dict) -> None:
        del d["waypoints"][2]["duration"]
        d["waypoints"][2]["t"] = 0.5
    msg = _bad(back_in_time)
    assert "waypoints[2].t" in msg


def test_segment_must_name_a_waypoint() -> None:
    msg = _bad(lambda d: d["segments"][0].update(end="nowhere"))
    assert "segments[0].end" in msg and "nowhere" in msg


def test_flips_need_kind_flip_and_a_stop() -> None:
    assert "kind" in _bad(lambda d: d["waypoints"][1].update(flips=1))

    def free_flip(d: dict) -> None:
        d["kind"] = "flip"
        d["waypoints"][1].update(flips=1, stop=False)
    assert "waypoints[1].flips" in _bad(free_flip)


def test_short_vector_is_refused() -> None:
    msg = _bad(lambda d: d["waypoints"][2].update(p=[0.1, 0.2]))
    assert "waypoints[2].p" in msg and "3 numbers" in msg


def test_bad_toml_syntax_names_the_file(tmp_path: Path) -> None:
    p = tmp_path / "broken.toml"
    p.write_text('kind = "smooth"\nplane = \n')
    with pytest.raises(ConfigError, match=r"broken\.toml"):
        load_trajectory(p)


def test_name_must_match_the_file(tmp_path: Path) -> None:
    p = tmp_path / "mine.toml"
    p.write_text('name = "other"\nkind = "smooth"\nplane = "xz"\n')
    with pytest.raises(ConfigError, match=r"mine.toml.name"):
        load_trajectory(p)
