"""rtmpc.imitation.hemisphere: the quaternion sign the network sees, alike for every flip."""

from __future__ import annotations

import numpy as np
import pytest

from protocol import REPO, load_reference
from rtmpc.imitation import canonical_hemispheres, canonical_nominal

REF = REPO / "references" / "flips_10.npz"


def test_ten_flips_alike() -> None:
    """The ten flips' reference: the expert's path ends each flip on -q, so its hovers between
    flips alternate +1 / -1; the canonical one hovers at +1 throughout, holds the same rotations,
    jumps sign once per flip and repeats the first flip's quaternions in every later flip."""
    ref = load_reference(REF)
    q = ref.x[:, 6:10]
    c = canonical_hemispheres(q)
    np.testing.assert_allclose(np.abs(np.sum(c * q, axis=1)), 1.0, atol=1e-9)  # same rotations
    upright = np.abs(q[:, 0]) > 0.999
    assert np.unique(np.sign(q[upright, 0])).tolist() == [-1.0, 1.0]
    assert np.all(c[upright, 0] > 0.999)
    assert np.all(c[np.abs(c[:, 0]) >= 0.1, 0] >= 0.1)
    jumps = np.flatnonzero(np.sum(c[1:] * c[:-1], axis=1) < 0)
    assert jumps.size == 10 and np.sum(np.sum(q[1:] * q[:-1], axis=1) < 0) == 0
    # around its sign jump, flip k's quaternions are flip 1's; on the expert's path the odd
    # flips are the first one negated
    h = int(np.min(np.diff(jumps))) // 2
    for k in range(1, 10):
        a, b = slice(jumps[k] - h, jumps[k] + h), slice(jumps[0] - h, jumps[0] + h)
        np.testing.assert_allclose(c[a], c[b], atol=2e-3)
        np.testing.assert_allclose(q[a], (-1) ** k * q[b], atol=2e-3)


def test_hysteresis_and_states() -> None:
    w = np.array([1.0, 0.05, -0.05, -0.2, -0.05, 0.05, 0.5])
    q = np.c_[w, np.sqrt(1 - w ** 2), np.zeros(7), np.zeros(7)]
    c = canonical_hemispheres(q)
    # the sign holds inside |w| < 0.1 and follows w outside it
    np.testing.assert_array_equal(np.sign(np.sum(c * q, axis=1)), [1, 1, 1, -1, -1, -1, 1])
    x = np.zeros((7, 13))
    x[:, 6:10] = q
    x[:, 0] = np.arange(7)
    xn = canonical_nominal(x)
    np.testing.assert_array_equal(xn[:, 6:10], c)
    np.testing.assert_array_equal(xn[:, 0], x[:, 0])
    assert xn is not x and np.array_equal(x[:, 6:10], q)  # the input is left alone


def test_bad_input() -> None:
    with pytest.raises(ValueError, match="T, 4"):
        canonical_hemispheres(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="hysteresis"):
        canonical_hemispheres(np.zeros((3, 4)), hysteresis=1.0)
