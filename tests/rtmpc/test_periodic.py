"""The phase map of repeated blocks: its arithmetic, its artifact field, its detection."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from protocol import (
    REPO,
    DecodeError,
    PhaseMap,
    ReferenceArtifact,
    decode_policy,
    load_policy,
    load_reference,
    save_policy,
)
from rtmpc.imitation import find_phase_map, phased
from tests.protocol.test_artifacts import _bytes_of, _npz, _parts, _policy

DT = 0.01


def test_phase_map_arithmetic() -> None:
    ph = PhaseMap(start=1.0, period=0.5, repeats=4)
    # before the repeats and in the first one: unchanged; in repeat k: t - k period;
    # after the last repeat: continues from the first one's end
    for t, want in ((0.0, 0.0), (0.99, 0.99), (1.2, 1.2), (1.5, 1.0), (1.7, 1.2),
                    (2.6, 1.1), (2.99, 1.49), (3.0, 1.5), (3.4, 1.9), (9.0, 7.5)):
        assert ph(t) == pytest.approx(want, abs=1e-12)
    ts = np.linspace(-0.5, 6.0, 1301)
    np.testing.assert_allclose(ph.array(ts), np.array([ph(float(s)) for s in ts]), atol=1e-12)


@pytest.mark.parametrize("kw", [{"start": -0.1}, {"period": 0.0}, {"period": float("nan")},
                                {"repeats": 1}, {"repeats": 2.5}, {"repeats": True}])
def test_phase_map_refuses_nonsense(kw: dict[str, object]) -> None:
    args: dict[str, object] = {"start": 0.5, "period": 0.2, "repeats": 3, **kw}
    with pytest.raises(ValueError, match="phase"):
        PhaseMap(**args)  # type: ignore[arg-type]


def test_policy_artifact_carries_its_phase_map(tmp_path: Path,
                                               rng: np.random.Generator) -> None:
    pol = _policy(rng)
    save_policy(tmp_path / "plain.npz", pol)
    assert load_policy(tmp_path / "plain.npz").phase is None   # absent: trajectory time
    assert _parts((tmp_path / "plain.npz").read_bytes())[0]["version"] == 1
    ph = PhaseMap(start=0.1, period=0.12, repeats=3)
    save_policy(tmp_path / "phase.npz", replace(pol, phase=ph))
    assert load_policy(tmp_path / "phase.npz").phase == ph
    # version 2, so a reader of version 1 refuses it rather than ignore the map
    assert _parts((tmp_path / "phase.npz").read_bytes())[0]["version"] == 2


@pytest.mark.parametrize(("phase", "why"), [
    ([0.1, 0.12, 3], "meta.phase must be"),
    ({"start": 0.1, "period": 0.12}, "meta.phase must be"),
    ({"start": 0.1, "period": 0.12, "repeats": 1}, "repeats"),
    ({"start": 0.1, "period": 0.12, "repeats": "3"}, "repeats"),
    ({"start": 0.1, "period": -0.12, "repeats": 3}, "period"),
    ({"start": 7.0, "period": 0.12, "repeats": 3}, "start"),
])
def test_bad_phase_maps_are_decode_errors(tmp_path: Path, rng: np.random.Generator,
                                          phase: object, why: str) -> None:
    meta, arrays = _parts(_bytes_of(save_policy, _policy(rng), tmp_path))
    meta["phase"], meta["version"] = phase, 2
    with pytest.raises(DecodeError, match=why):
        decode_policy(_npz(meta, arrays))


def test_phase_map_and_version_go_together(tmp_path: Path, rng: np.random.Generator) -> None:
    meta, arrays = _parts(_bytes_of(save_policy, _policy(rng), tmp_path))
    with pytest.raises(DecodeError, match="version 2"):
        decode_policy(_npz({**meta, "version": 2}, arrays))   # 2 without a map
    with pytest.raises(DecodeError, match="version 2"):
        decode_policy(_npz({**meta, "phase": {"start": 0.1, "period": 0.1, "repeats": 2}},
                           arrays))                          # a map in version 1
    with pytest.raises(DecodeError, match="version"):
        decode_policy(_npz({**meta, "version": 3}, arrays))


def _reference(blocks: int, jitter: float = 0.0) -> ReferenceArtifact:
    """Hover 0.5 s, `blocks` repeats of a 0.3 s bump in x and a pitch wobble, hover 0.4 s,
    a 0.6 s ramp down; jitter: added to the second repeat's x (no longer a repeat)."""
    lead, per, tail, down = 50, 30, 40, 60
    n = lead + blocks * per + tail + down
    x = np.zeros((n, 13))
    x[:, 2] = 0.3
    x[:, 6] = 1.0
    s = np.arange(per) / per
    for k in range(blocks):
        i = lead + k * per
        x[i:i + per, 0] = 0.05 * np.sin(np.pi * s) ** 2
        a = 0.2 * np.sin(2 * np.pi * s)
        x[i:i + per, 6], x[i:i + per, 8] = np.cos(a / 2), np.sin(a / 2)
    if jitter and blocks > 1:
        x[lead + per + 7, 0] += jitter
    x[n - down:, 2] = np.linspace(0.3, 0.0, down)
    u = np.zeros((n, 3))
    u[:, 0] = 7.4e-3
    return ReferenceArtifact("bumps", DT, DT * np.arange(n), x, u, ((0.5, 0.5 + 0.3 * blocks),))


def test_finds_the_repeats_of_a_reference() -> None:
    ph = find_phase_map(_reference(4))
    assert ph is not None
    assert ph.period == pytest.approx(0.3)
    assert ph.repeats == 4
    # the repetition starts in the hover before the first bump: the block there equals the
    # hover that follows each bump, so the time input can jump back without a seam
    assert 0.5 - 0.3 < ph.start <= 0.5 + 1e-12


def test_no_repeats_no_phase_map() -> None:
    assert find_phase_map(_reference(1)) is None
    assert find_phase_map(_reference(2, jitter=1e-3)) is None   # not an exact repeat
    hover = _reference(0)
    assert find_phase_map(hover) is None   # a constant stretch is no block


def test_the_ten_flips_are_ten_repeats_of_one_block() -> None:
    ref = load_reference(REPO / "references" / "flips_10.npz")
    ph = find_phase_map(ref)
    assert ph is not None and ph.repeats == 10
    flip_start = float(ref.t[np.argmax(np.linalg.norm(ref.x[:, 10:13], axis=1) > 1e-3)])
    assert ph.start < flip_start < ph.start + ph.period
    # inside the repeats every time holds the reference state its mapped time holds in the
    # first repeat (canonical sign); what follows the repeats maps past the first repeat's
    # end, in order, so no two different reference stretches share a time input
    from rtmpc.imitation import canonical_nominal

    x = canonical_nominal(ref.x)
    end = ph.start + ph.repeats * ph.period
    inside = ref.t < end - 1e-9
    i = np.rint(ph.array(ref.t) / ref.dt).astype(int)
    np.testing.assert_allclose(x[i[inside]], x[inside], atol=1e-9)
    after = ph.array(ref.t[~inside])
    assert after[0] == pytest.approx(ph.start + ph.period)
    assert np.all(np.diff(after) > 0)
    assert ph.array(ref.t[inside]).max() < ph.start + ph.period


def test_phased_maps_only_the_time_column(rng: np.random.Generator) -> None:
    X = rng.normal(size=(50, 14))
    X[:, 13] = np.linspace(0.0, 3.0, 50)
    ph = PhaseMap(0.5, 0.4, 3)
    Y = phased(X, ph)
    np.testing.assert_array_equal(Y[:, :13], X[:, :13])
    np.testing.assert_allclose(Y[:, 13], ph.array(X[:, 13]))
    assert phased(X, None) is X
    assert not np.array_equal(Y[:, 13], X[:, 13])
