"""TOML configuration loaders: robot parameters and actuator calibration.

Every malformed file raises protocol.config.ConfigError naming the key and the value;
nothing else escapes, even for random bytes (hypothesis).
"""

from __future__ import annotations

import re
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import ConfigError, Section
from robot_model import (
    DEFAULT_ACTUATORS_TOML,
    DEFAULT_ROBOT_TOML,
    RobotParams,
    load_actuators,
    load_robot_params,
)

ROBOT_TEXT = DEFAULT_ROBOT_TOML.read_text()
ACT_TEXT = DEFAULT_ACTUATORS_TOML.read_text()


def _write(tmp: Path, text: str | bytes, name: str = "cfg.toml") -> Path:
    p = tmp / name
    if isinstance(text, bytes):
        p.write_bytes(text)
    else:
        p.write_text(text)
    return p


def _set(text: str, key: str, value: str, nth: int = 0) -> str:
    """Replace the value of the nth `key = ...` line (comments dropped)."""
    pat = re.compile(rf"^{re.escape(key)}\s*=.*$", re.M)
    matches = list(pat.finditer(text))
    m = matches[nth]
    return text[:m.start()] + f"{key} = {value}" + text[m.end():]


def test_default_files_load() -> None:
    p = load_robot_params()
    assert p == RobotParams()  # the dataclass defaults are Table S1, as is the file
    bank, dac = load_actuators()
    assert len(bank.maps) == 4
    assert [m.kind for m in bank.maps] == ["quadratic", "quadratic", "quadratic", "table"]
    assert dac.flap_frequency == 330.0


@pytest.mark.parametrize(("key", "value", "match"), [
    ("mass", "0.0", r"robot\.mass: must be > 0"),
    ("mass", "-1e-3", r"robot\.mass"),
    ("mass", '"heavy"', r"robot\.mass: expected a number"),
    ("mass", "true", r"robot\.mass: expected a number"),
    ("mass", "nan", r"robot\.mass: must be finite"),
    ("mass", "inf", r"robot\.mass: must be finite"),
    ("mass", "1" + "0" * 400, r"robot\.mass: must be finite"),
    ("inertia", "[1e-8, 1e-8]", r"robot\.inertia: expected 3 numbers"),
    ("inertia", "[1e-8, 0.0, 1e-8]", r"robot\.inertia\[1\]: must be > 0"),
    ("inertia", "[1e-8, nan, 1e-8]", r"robot\.inertia\[1\]: expected a finite number"),
    ("inertia", "[1e-8, 1" + "0" * 400 + ", 1e-8]", r"robot\.inertia\[1\]"),
    ("inertia", "1e-8", r"robot\.inertia: expected a list"),
    ("arm_x", "2.0", r"robot\.arm_x: must be <= 1"),
    ("drag_translational", "-0.1", r"robot\.drag_translational: must be >= 0"),
    ("gravity", "0", r"robot\.gravity"),
])
def test_bad_robot_values(tmp_path: Path, key: str, value: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        load_robot_params(_write(tmp_path, _set(ROBOT_TEXT, key, value)))


def test_robot_missing_and_unknown_keys(tmp_path: Path) -> None:
    text = re.sub(r"^mass\s*=.*$", "", ROBOT_TEXT, flags=re.M)
    with pytest.raises(ConfigError, match=r"robot\.mass: missing key"):
        load_robot_params(_write(tmp_path, text))
    with pytest.raises(ConfigError, match=r"unknown key\(s\) masss"):
        load_robot_params(_write(tmp_path, ROBOT_TEXT + "masss = 1.0\n"))
    with pytest.raises(ConfigError, match=r"robot: missing table"):
        load_robot_params(_write(tmp_path, "[robots]\nmass = 1.0\n"))
    with pytest.raises(ConfigError, match="expected a table"):
        load_robot_params(_write(tmp_path, "robot = 3\n"))
    # the gravity key is optional
    text = re.sub(r"^gravity\s*=.*$", "", ROBOT_TEXT, flags=re.M)
    assert load_robot_params(_write(tmp_path, text)).gravity == 9.81


def test_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="file not found"):
        load_robot_params(tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match="cannot read"):
        load_robot_params(tmp_path)  # a directory
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_robot_params(_write(tmp_path, "[robot\nmass = "))
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_robot_params(_write(tmp_path, b"[robot]\nname = \"\xff\xfe\"\n"))
    with pytest.raises(ConfigError, match=r"not UTF-8|not valid TOML"):
        load_actuators(_write(tmp_path, b"\x00\x9f\x92\x96"))


@pytest.mark.parametrize(("key", "value", "nth", "match"), [
    ("kind", '"cubic"', 0, r"module\[0\]\.kind: must be one of"),
    ("v0", "-5.0", 0, r"module\[0\]\.v0: must be >= 0"),
    ("gain", "0.0", 1, r"module\[1\]\.gain: must be > 0"),
    ("v_max", "400.0", 2, r"v0 < v_max"),
    ("v_max", "2500.0", 0, r"above the amplifier limit"),
    ("volts", "[0.0, 500.0]", 0, r"same length"),
    ("volts", "[]", 0, r"same length"),
    ("forces", "[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]", 0, r"no lift"),
    ("volts", "[0.0, 500.0, 400.0, 900.0, 1100.0, 1300.0, 1500.0, 1700.0, 1850.0]", 0,
     r"increase strictly"),
    ("v_max", "10.0", 3, r"no lift"),
    ("flap_frequency", "0.5", 0, r"dac\.flap_frequency: must be >= 1"),
    ("amplifier_gain", '"x"', 0, r"dac\.amplifier_gain: expected a number"),
])
def test_bad_actuator_values(tmp_path: Path, key: str, value: str, nth: int, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        load_actuators(_write(tmp_path, _set(ACT_TEXT, key, value, nth)))


def test_actuator_structure_errors(tmp_path: Path) -> None:
    head, _, _ = ACT_TEXT.partition("[[module]]")
    with pytest.raises(ConfigError, match="exactly four"):
        load_actuators(_write(tmp_path, head))
    three = ACT_TEXT[: ACT_TEXT.rindex("[[module]]")]
    with pytest.raises(ConfigError, match="exactly four"):
        load_actuators(_write(tmp_path, three))
    with pytest.raises(ConfigError, match="exactly four"):
        load_actuators(_write(tmp_path, head.replace("[dac]", "module = 4\n[dac]")))
    with pytest.raises(ConfigError, match="expected a table"):
        load_actuators(_write(tmp_path, head.replace("[dac]", "module = [1, 2, 3, 4]\n[dac]")))
    with pytest.raises(ConfigError, match=r"module\[0\]: unknown key"):
        load_actuators(_write(tmp_path, ACT_TEXT.replace('kind = "quadratic"       # f',
                                                         'colour = 1\nkind = "quadratic" # f')))
    no_dac = ACT_TEXT.replace("[dac]", "[dacs]")
    with pytest.raises(ConfigError, match=r"dac: missing table"):
        load_actuators(_write(tmp_path, no_dac))


def test_section_helpers() -> None:
    s = Section({"a": 3, "b": [1, 2], "c": "x", "d": True}, "f.toml:t")
    assert s.int("a", lo=0, hi=5) == 3
    assert s.floats("b", 2) == (1.0, 2.0)
    assert s.str("c", choices=("x", "y")) == "x"
    assert s.bool("d") is True
    assert s.float("missing", 2.5) == 2.5
    for call, match in [(lambda: s.int("a", hi=2), r"f\.toml:t\.a: must be <= 2"),
                        (lambda: s.int("b"), "expected an integer"),
                        (lambda: s.bool("a"), "expected true or false"),
                        (lambda: s.str("a"), "expected a string"),
                        (lambda: s.str("c", choices=("y",)), "must be one of"),
                        (lambda: s.float("a", lo=3.0, lo_open=True), "must be > 3"),
                        (lambda: s.floats("b", lo=1.5), r"b\[0\]: must be >= 1.5"),
                        (lambda: s.floats("b", hi=1.5), r"b\[1\]: must be <= 1.5"),
                        (lambda: s.sub("zz"), "missing table"),
                        (lambda: s.unknown_keys(["a"]), "unknown key")]:
        with pytest.raises(ConfigError, match=match):
            call()
    assert s.sub("zz", default_empty=True).has("x") is False


# --- hypothesis: only ConfigError escapes -------------------------------------------------

_TOML_VALUES = st.one_of(
    st.integers(min_value=-(2**70), max_value=2**70).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(
        lambda f: "nan" if f != f else ("inf" if f == float("inf") else
                                        "-inf" if f == float("-inf") else repr(f))),
    st.booleans().map(lambda b: "true" if b else "false"),
    st.text(max_size=8).map(lambda s: '"' + s.replace("\\", "").replace('"', "") + '"'),
    st.lists(st.floats(-1e4, 1e4), max_size=12).map(lambda xs: "[" + ", ".join(map(repr, xs))
                                                    + "]"),
    st.just("{}"), st.just("[]"), st.just("[[1], 2]"), st.just("1979-05-27"),
)


def _keys(text: str) -> list[str]:
    return sorted(set(re.findall(r"^(\w+)\s*=", text, re.M)))


def _only_config_errors(load: object, path: Path) -> None:
    try:
        load(path)  # type: ignore[operator]
    except ConfigError:
        pass


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_fuzz_robot_config_values(data: st.DataObject) -> None:
    key = data.draw(st.sampled_from(_keys(ROBOT_TEXT)))
    text = _set(ROBOT_TEXT, key, data.draw(_TOML_VALUES))
    with tempfile.TemporaryDirectory() as d:
        _only_config_errors(load_robot_params, _write(Path(d), text))


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_fuzz_actuator_config_values(data: st.DataObject) -> None:
    key = data.draw(st.sampled_from(_keys(ACT_TEXT)))
    nth = data.draw(st.integers(0, len(re.findall(rf"^{key}\s*=", ACT_TEXT, re.M)) - 1))
    text = _set(ACT_TEXT, key, data.draw(_TOML_VALUES), nth)
    with tempfile.TemporaryDirectory() as d:
        _only_config_errors(load_actuators, _write(Path(d), text))


@settings(max_examples=100, deadline=None, derandomize=True)
@given(blob=st.binary(max_size=512))
def test_fuzz_config_random_bytes(blob: bytes) -> None:
    with tempfile.TemporaryDirectory() as d:
        p = _write(Path(d), blob)
        _only_config_errors(load_robot_params, p)
        _only_config_errors(load_actuators, p)
