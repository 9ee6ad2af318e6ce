"""What each DAgger fine-tuning is fitted on: the demonstrations so far, the initial set with
keep_initial, and the network's time input through the phase map. The rollouts, the NMPC and
the fit are stand-ins here (the reduced chain in tests/test_train_chain.py runs the real ones)."""

from __future__ import annotations

from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

import rtmpc.dagger as dg
from protocol.artifacts import PhaseMap
from rtmpc.augment import Dataset
from rtmpc.bc import BcConfig, FitResult

T = 60
DT = 0.005


@dataclass
class _Flight:
    t0: float
    metrics: dict[str, Any] = field(default_factory=dict)

    def tracking_samples(self, dt: float, duration: float) -> tuple[np.ndarray, np.ndarray]:
        t = np.arange(20) * dt + self.t0
        x = np.zeros((t.size, 13))
        x[:, 6] = 1.0
        x[:, 0] = t
        return t, x


def _run(monkeypatch: pytest.MonkeyPatch, iterations: int, keep: bool,
         phase: PhaseMap | None, initial: Dataset | None) -> list[np.ndarray]:
    """Run dg.dagger with stand-ins; the X of every fine-tuning, in order."""
    seen: list[np.ndarray] = []
    flights = iter(_Flight(0.1 * k) for k in range(iterations))

    def fake_fly(*_a: Any, **_k: Any) -> _Flight:
        return next(flights)

    def fake_relabel(_nmpc: Any, _ref: Any, t: np.ndarray, x: np.ndarray,
                     **_k: Any) -> dg.Relabelled:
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
    cfg = dg.DaggerConfig(iterations=iterations, keep_initial=keep)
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
