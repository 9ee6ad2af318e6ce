"""The exported C policy through ctypes (flight_server.control.CPolicy) in the core's slot.

The 8-neuron saccade policy's C (rtmpc export-c's sources, host library) against the NumPy
runtime on states along the saccade: float32 within 1e-5 of each output's peak, q15 within
1e-2 of the output std (the bounds of docs/embedded.md). A library of another artifact, a
missing one and an unbuilt export are refused with a ConfigError; the config keys and the
command-line override reach the core, and the saccade flies in lockstep with the C in the
server core as it does with the NumPy runtime.
"""

from __future__ import annotations

import dataclasses
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from flight_server.control import (
    CPolicy,
    CPolicyConfig,
    PolicyRuntime,
    PolicySlot,
    artifact_digest,
)
from flight_server.core import build_core, core_config_from
from flight_server.shell.cli import build_parser
from hil.evaluate import fly
from hil.lockstep import DEFAULT_CONFIG
from protocol import ConfigError, PolicyArtifact, Section, load_policy, load_reference
from robot_model import quat_exp, quat_mul, quat_normalize
from rtmpc.embedded import write_sources

REPO = Path(__file__).resolve().parents[2]
POLICY = REPO / "policies" / "saccade_h8.npz"

pytestmark = pytest.mark.skipif(shutil.which("cc") is None or shutil.which("make") is None,
                                reason="no host C compiler or make")


def _build(art: PolicyArtifact, out: Path) -> Path:
    write_sources(art, out)
    subprocess.run(["make", "-s", "-C", str(out), "lib"], check=True, timeout=120)
    return out / "build" / "host" / "libpolicy.so"


@pytest.fixture(scope="module")
def art() -> PolicyArtifact:
    return load_policy(POLICY)


@pytest.fixture(scope="module")
def exports(tmp_path_factory: pytest.TempPathFactory, art: PolicyArtifact) -> Path:
    """A folder of exports: saccade/ (the 8-neuron policy) and other/ (its first weight
    changed: another artifact of the same name)."""
    root = tmp_path_factory.mktemp("exports")
    _build(art, root / "saccade")
    w = [np.array(a, dtype=float) for a in art.weights]
    w[0][0, 0] += 1e-3
    _build(dataclasses.replace(art, weights=tuple(w)), root / "other")
    return root


def _states(art: PolicyArtifact, rng: np.random.Generator, n: int = 400) -> list[tuple]:
    """(p, v, q, omega, t) along the expert's saccade, perturbed (2 cm, 0.1 m/s, 0.2 rad,
    2 rad/s), t over [-0.1, duration + 0.1] s (both clamps)."""
    out = []
    for t in np.linspace(-0.1, art.duration + 0.1, n):
        k = int(np.clip(round(t / art.dt), 0, len(art.t) - 1))
        x = np.asarray(art.x_mpc[k], dtype=float)
        q = quat_normalize(quat_mul(x[6:10], quat_exp(rng.normal(scale=0.2, size=3))))
        out.append((x[0:3] + rng.normal(scale=0.02, size=3),
                    x[3:6] + rng.normal(scale=0.1, size=3), q,
                    x[10:13] + rng.normal(scale=2.0, size=3), float(t)))
    return out


def _outputs(policy: PolicySlot, states: list[tuple]) -> tuple[np.ndarray, np.ndarray]:
    u, w = [], []
    for p, v, q, omega, t in states:
        out = np.zeros(3)
        policy(p, v, q, omega, t, out=out)
        u.append(out)
        w.append(np.array(policy.omega_nn))
    return np.asarray(u), np.asarray(w)


def test_c_matches_the_numpy_runtime(exports: Path, art: PolicyArtifact,
                                     rng: np.random.Generator) -> None:
    lib = exports / "saccade" / "build" / "host" / "libpolicy.so"
    states = _states(art, rng)
    u_py, w_py = _outputs(PolicyRuntime(art), states)
    u_f, w_f = _outputs(CPolicy(lib, art, "f32"), states)
    rel = np.max(np.abs(u_f - u_py), axis=0) / np.max(np.abs(u_py), axis=0)
    assert np.all(rel <= 1e-5), rel
    assert np.max(np.abs(w_f - w_py)) / np.max(np.abs(w_py)) <= 1e-5
    u_q, w_q = _outputs(CPolicy(lib, art, "q15"), states)
    assert np.all(np.max(np.abs(u_q - u_py), axis=0) / art.out_std <= 1e-2)
    assert np.max(np.abs(w_q - w_py)) <= 1e-5  # rad/s: Q20 inputs, Q30 alignment
    # the result without `out` is the same numbers
    p, v, q, omega, t = states[100]
    c = CPolicy(lib, art, "f32")
    assert np.array_equal(c(p, v, q, omega, t), u_f[100])


def test_a_library_of_another_artifact_is_refused(exports: Path, art: PolicyArtifact) -> None:
    other = exports / "other" / "build" / "host" / "libpolicy.so"
    with pytest.raises(ConfigError, match="another artifact"):
        CPolicy(other, art, "f32")
    with pytest.raises(ConfigError, match="does not exist"):
        CPolicy(exports / "none.so", art, "f32")
    with pytest.raises(ConfigError, match="variant"):
        CPolicy(exports / "saccade" / "build" / "host" / "libpolicy.so", art, "q31")
    with pytest.raises(ConfigError, match="residual"):  # same arrays, taken about a nominal
        CPolicy(exports / "saccade" / "build" / "host" / "libpolicy.so",
                dataclasses.replace(art, residual=True), "f32")
    # the shipped 128-neuron policy is another artifact of the same trajectory
    with pytest.raises(ConfigError, match="another artifact"):
        build_core(DEFAULT_CONFIG, c_policy=exports / "saccade")
    assert artifact_digest(art) != artifact_digest(load_policy(REPO / "policies" /
                                                               "saccade.npz"))


def test_config_paths_and_folders(exports: Path, art: PolicyArtifact, tmp_path: Path) -> None:
    sec = Section({"core": {"c_policy": "exports/saccade", "c_policy_variant": "q15"}},
                  "x.toml")
    cfg = core_config_from(sec, 1000, tmp_path).c_policy
    assert cfg == CPolicyConfig(tmp_path / "exports" / "saccade", "q15")
    assert not core_config_from(Section({}, "x.toml"), 1000).c_policy.enabled
    with pytest.raises(ConfigError, match="c_policy_variant"):
        core_config_from(Section({"core": {"c_policy_variant": "f64"}}, "x.toml"), 1000)
    lib = exports / "saccade" / "build" / "host" / "libpolicy.so"
    # a library, an export folder, a folder of exports NAME/ (other/ is no trajectory's)
    for path in (lib, exports / "saccade", exports):
        assert CPolicyConfig(path).libraries() == {"saccade": lib}
    with pytest.raises(ConfigError, match="does not exist"):
        CPolicyConfig(tmp_path / "missing").libraries()
    unbuilt = tmp_path / "saccade"
    write_sources(art, unbuilt)
    with pytest.raises(ConfigError, match="make -C"):
        CPolicyConfig(unbuilt).libraries()
    with pytest.raises(ConfigError, match="make -C"):   # in a folder of exports too
        CPolicyConfig(tmp_path).libraries()
    alternative = tmp_path / "alt" / "saccade_h8"   # not built, and no trajectory's
    write_sources(art, alternative)
    with pytest.raises(ConfigError, match="no export folder"):
        CPolicyConfig(alternative.parent).libraries()
    with pytest.raises(ConfigError, match="not loaded"):
        CPolicyConfig(lib).runtimes({})
    ns = build_parser().parse_args(["--config", "c.toml", "--c-policy", str(lib),
                                    "--c-policy-variant", "q15"])
    assert (ns.c_policy, ns.c_policy_variant) == (lib, "q15")


def test_the_saccade_flies_with_the_c_policy_in_the_core(exports: Path,
                                                        art: PolicyArtifact) -> None:
    ref = load_reference(REPO / "references" / "saccade.npz")
    core = build_core(DEFAULT_CONFIG, policy_override=POLICY, c_policy=exports,
                      c_policy_variant="f32")
    policy, _ = core._runtime("saccade")
    assert isinstance(policy, CPolicy) and policy.variant == "f32"
    calls = [0]
    fn = policy._fn

    def counted(*args: int) -> None:
        calls[0] += 1
        fn(*args)

    policy._fn = counted
    c = fly(ref, core=core, seed=0).metrics
    assert calls[0] > 4000  # the policy ran in C on every tick of TRACKING (~4400)
    numpy = fly(ref, core=build_core(DEFAULT_CONFIG, policy_override=POLICY), seed=0).metrics
    assert c["success"] and numpy["success"]
    assert c["tube_exits"] == 0
    assert abs(c["rms_position_cm"] - numpy["rms_position_cm"]) < 0.05
