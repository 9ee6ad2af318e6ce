"""Repeated blocks of a reference: the PhaseMap a policy's time input can use.

A trajectory such as the ten flips is one block (hover, flip, hover) flown ten times at the
same place. A network indexed by trajectory time learns each repeat separately, with a tenth
of the data each; with the PhaseMap every repeat shares the first one's time input, so the
network learns the block once from all of them. Only exact repeats qualify: the reference
states (quaternions in the canonical hemisphere, rtmpc.hemisphere) and inputs must agree to
`tol` between every repeat, so the network's other inputs and its labels are the same
function of the phase in every repeat.
"""

from __future__ import annotations

import numpy as np

from protocol import PhaseMap, ReferenceArtifact
from rtmpc.imitation.hemisphere import canonical_nominal


def find_phase_map(ref: ReferenceArtifact, *, min_period: float = 0.1,
                   tol: float = 1e-9) -> PhaseMap | None:
    """The PhaseMap of the repeats that cover most of `ref` (None if no block of at least
    min_period s that is not constant repeats at least twice back to back). Ties go to the
    shorter period; the block starts where the repetition starts, so the time input jumps back
    inside a stretch that is the same before and after the jump."""
    x = canonical_nominal(np.asarray(ref.x, dtype=float))
    z = np.concatenate((x, np.asarray(ref.u, dtype=float)), axis=1)
    z = z / np.maximum(np.abs(z).max(axis=0), 1.0)
    lo = max(1, int(np.ceil(min_period / ref.dt - 1e-9)))
    best: tuple[int, int, int] | None = None   # (covered samples, -period, start)
    for n in range(lo, z.shape[0] // 2 + 1):
        same = np.max(np.abs(z[:-n] - z[n:]), axis=1) <= tol   # z[i] == z[i + n]
        if not same.any():
            continue
        i0, length = _longest_run(same)
        repeats = (length + n) // n   # states i0 .. i0 + length - 1 + n hold the repeats
        block = z[i0:i0 + n]
        if repeats < 2 or np.ptp(block, axis=0).max() <= tol:
            continue
        key = (repeats * n, -n, i0)
        if best is None or key[:2] > best[:2]:
            best = key
    if best is None:
        return None
    covered, neg_n, i0 = best
    return PhaseMap(start=float(ref.t[i0]), period=float(-neg_n * ref.dt),
                    repeats=covered // -neg_n)


def _longest_run(mask: np.ndarray) -> tuple[int, int]:
    """(first index, length) of the longest run of True in mask (N,) (which has a True)."""
    m = np.concatenate(([False], mask, [False])).astype(np.int8)
    d = np.diff(m)
    starts, ends = np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]
    k = int(np.argmax(ends - starts))
    return int(starts[k]), int(ends[k] - starts[k])


def phased(X: np.ndarray, phase: PhaseMap | None) -> np.ndarray:
    """Network inputs X (N, 14) with their time column (s) mapped by `phase` (a copy; X itself
    when phase is None): the rows as PolicyRuntime feeds the network."""
    if phase is None:
        return X
    out = np.array(X, dtype=float, copy=True)
    out[:, 13] = phase.array(out[:, 13])
    return out
