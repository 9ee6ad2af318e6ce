"""What each DAgger fine-tuning is fitted on: the demonstrations so far, the initial set with
keep_initial, and the network's time input through the phase map. The rollouts, the NMPC and
the fit are stand-ins here (the reduced chain in tests/rtmpc/test_chain.py runs the real ones)."""

from __future__ import annotations

from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

import rtmpc.imitation.dagger as dg
from protocol import PhaseMap
from rtmpc.imitation import BcConfig, Dataset, FitResult

T = 60
DT = 0.005


@dataclass
class _Flight:
    t0: float
    yaw: float = 0.0
    metrics: dict[str, Any] = field(default_factory=dict)

    def tracking_samples(self, dt: float, duration: float) -> tuple[np.ndarray, np.ndarray]:
        t = np.arange(20) * dt + self.t0
        x = np.zeros((t.size, 13))
        x[:, 6] = np.cos(self.yaw / 2)  # level, turned by yaw about z
        x[:, 9] = np.sin(self.yaw / 2)
        x[:, 0] = t
        x[:, 10] = 1.0  # a roll rate, which the turn moves onto the other axis
        return t, x


def _run(monkeypatch: pytest.MonkeyPatch, iterations: int, keep: bool,
         phase: PhaseMap | None, initial: Dataset | None, align: bool = False,
         yaw: float = 0.0, relabelled: list[np.ndarray] | None = None) -> list[np.ndarray]:
    """Run dg.dagger with stand-ins; the X of every fine-tuning, in order (and the states
    handed to the NMPC in `relabelled`)."""
    seen: list[np.ndarray] = []
    flights = iter(_Flight(0.1 * k, yaw) for k in range(iterations))

    def fake_fly(*_a: Any, **_k: Any) -> _Flight:
        return next(flights)

    def fake_relabel(_nmpc: Any, _ref: Any, t: np.ndarray, x: np.ndarray,
                     **_k: Any) -> dg.Relabelled:
        if relabelled is not None:
            relabelled.append(np.array(x))
        u = np.tile([7.4e-3, 0.0, 0.0], (t.size, 1))
        return dg.Relabelled(t=t, x=x, u=u, ok=np.ones(t.size, bool), solves=int(t.size))

    def fake_fit(X: np.ndarray, Y: np.ndarray, step: np.ndarray, cfg: BcConfig,
                 **kw: Any) -> FitResult:
        seen.append(np.array(X))
        return FitResult(kw["init"], 1, 1, 0.0, 0.0, 0.0)

    monkeypatch.setattr(dg, "fly", fake_fly)
    monkeypatch.setattr(dg, "relabel", fake_relabel)
    monkeypatch.setattr(dg, "fit", fake_fit)
    x_nom = np.zeros((T, 13))
    x_nom[:, 6] = 1.0
    G = np.vstack((np.eye(3), -np.eye(3)))
    h = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    cfg = dg.DaggerConfig(iterations=iterations, keep_initial=keep, align=align)
    ref: Any = SimpleNamespace(duration=T * DT)
    init: Any = "w0"
    dg.dagger(ref, None, init, lambda w: ref, x_nom, (G, h), np.ones(3), cfg,
              BcConfig(hidden=8), log=lambda _s: None, progress=False, phase=phase,
              initial=initial)
    return seen


def _initial(rng: np.random.Generator) -> Dataset:
    X = rng.normal(size=(50, 14))
    X[:, 13] = rng.uniform(0.0, T * DT, 50)
    return Dataset(X, rng.normal(size=(50, 3)), np.arange(50) % T, {"kind": "augmented"})


def test_fine_tuning_sets(monkeypatch: pytest.MonkeyPatch, rng: np.random.Generator) -> None:
    init = _initial(rng)
    alone = _run(monkeypatch, 3, False, None, init)
    assert [x.shape[0] for x in alone] == [20, 40, 60]   # the demonstrations so far (paper)
    kept = _run(monkeypatch, 3, True, None, init)
    assert [x.shape[0] for x in kept] == [70, 90, 110]   # and the initial set
    np.testing.assert_array_equal(kept[0][:50], init.X)
    np.testing.assert_array_equal(kept[2][50:], alone[2])


def test_fine_tuning_sees_the_phase_mapped_time(monkeypatch: pytest.MonkeyPatch,
                                                rng: np.random.Generator) -> None:
    init = _initial(rng)
    ph = PhaseMap(start=0.05, period=0.05, repeats=4)
    raw = _run(monkeypatch, 2, True, None, init)
    mapped = _run(monkeypatch, 2, True, ph, init)
    for a, b in zip(raw, mapped, strict=True):
        np.testing.assert_array_equal(b[:, :13], a[:, :13])
        np.testing.assert_allclose(b[:, 13], ph.array(a[:, 13]))
    assert not np.array_equal(raw[1][:, 13], mapped[1][:, 13])


def test_keep_initial_needs_the_initial_set(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ValueError, match="initial set"):
        _run(monkeypatch, 1, True, None, None)


def test_align_relabels_the_state_the_network_sees(monkeypatch: pytest.MonkeyPatch,
                                                   rng: np.random.Generator) -> None:
    init = _initial(rng)
    raw: list[np.ndarray] = []
    al: list[np.ndarray] = []
    fit_raw = _run(monkeypatch, 1, False, None, init, align=False, yaw=0.6, relabelled=raw)
    fit_al = _run(monkeypatch, 1, False, None, init, align=True, yaw=0.6, relabelled=al)
    # without: the yawed states as flown; with: the expert's heading (x_nom level, yaw 0),
    # the roll rate turned with the body, positions unchanged
    np.testing.assert_allclose(raw[0][:, 9], np.sin(0.3))
    np.testing.assert_allclose(al[0][:, 6:10], np.tile([1.0, 0.0, 0.0, 0.0], (20, 1)),
                               atol=1e-12)
    np.testing.assert_allclose(al[0][:, 10:12], np.tile([np.cos(0.6), np.sin(0.6)], (20, 1)),
                               atol=1e-12)
    np.testing.assert_array_equal(al[0][:, 0:6], raw[0][:, 0:6])
    # what the network is fitted on is the same either way (its inputs are aligned anyway)
    np.testing.assert_allclose(fit_al[0], fit_raw[0], atol=1e-12)
