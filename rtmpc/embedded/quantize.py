"""The fixed-point form of a policy for cores without an FPU (firmware/policy/policy_q15.c).

Hidden-layer and output weights and the activations are q15 (int16) with one power-of-two
scale per neuron: row j holds round(w 2^(15 - e_j)), e_j = ceil(log2 max(|w_j|, |b_j|)).
The first layer, the one the output is most sensitive to (q15 there leaves 1e-2 of the
output std), holds 24-bit significands round(w 2^(24 - e_j)) in int32. A row's bias is
round(b 2^F_j) in its accumulator's format F_j = (weight bits) - e_j + (fraction bits of the
layer's input), and the 64-bit sum is shifted by F_j - 16 to a Q16 pre-activation for the
tanh table. The network's inputs are normalised into Q20 (int32, +-2048 standard deviations;
int16 inputs are too coarse for the network's gain: 7e-3 of the output std in Q12) by an
integer multiply and shift. The output layer carries out_std and out_mean folded in (as the
NumPy runtime folds them) and writes u_k in Q(policy_q_u[k]); the two torques share one
scale so that they can be turned into the body frame together.

Formats (policy.h): p, v Q24; quaternions Q30; omega Q20; time in integer microseconds.
q15 rather than q31 for the n^2 part: a Cortex-M0 multiplies 32 x 32 -> 32 bits only (MULS),
so a q15 x q15 product is one instruction and a q31 product a library call; 16-bit weights
also halve the flash of the float32 tables. The error left is in docs/embedded.md, with the
flights that show it does not matter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flight_server.control.cpolicy import Q_OMEGA, Q_P, Q_QUAT, T_SCALE
from protocol import PolicyArtifact

Q_XN = 20
Q_H = 15
Q_W1 = 24  # significand bits of the first layer's weights (int32)
TANH_STEPS = 512  # table entries past 0; step 1/64 (Q16 >> 10), so |z| <= 8
DEGENERATE_N2 = math.floor((1e-6 * 2.0**30) ** 2)  # DEGENERATE_SIN in Q30, squared
INPUT_SCALES = (2.0**Q_P,) * 6 + (2.0**Q_QUAT,) * 4 + (2.0**Q_OMEGA,) * 3 + (T_SCALE,)
"""Integer per unit of each network input (14): p, v, q_nn, omega_nn, t (microseconds)."""


@dataclass(frozen=True)
class FixedLayer:
    """One layer: w (rows, cols) int16 (int32 in the first layer), b (rows,) int32 (int64 in
    the first layer) in the accumulator's format,
    shift (rows,): the right shift from the accumulator to the row's output format."""

    w: np.ndarray
    b: np.ndarray
    shift: np.ndarray


@dataclass(frozen=True)
class FixedPolicy:
    """The integer tables of a policy (formats: module docstring)."""

    layers: tuple[FixedLayer, FixedLayer, FixedLayer]
    q_u: tuple[int, int, int]
    in_mean: np.ndarray
    in_mul: np.ndarray
    in_shift: np.ndarray
    r1: np.ndarray
    qref: np.ndarray
    tanh: np.ndarray
    dt_us: int
    duration_us: int
    dt_recip_q30: int
    phase_us: tuple[int, int, int] | None


def _exponents(w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """e_j = ceil(log2 max(|w_j|, |b_j|)) per row (0 for an all-zero row)."""
    m = np.maximum(np.max(np.abs(w), axis=1), np.abs(b))
    return np.where(m > 0, np.ceil(np.log2(np.where(m > 0, m, 1.0))), 0).astype(int)


def _layer(w: np.ndarray, b: np.ndarray, e: np.ndarray, in_frac: int, out_frac: int | None,
           out_shift: int = 0, bias_bits: int = 32, w_frac: int = Q_H) -> FixedLayer:
    """A layer whose input has `in_frac` fraction bits and whose weights are w_frac-bit
    significands (15: int16; 24: int32); rows shift to Q(out_frac) (a hidden layer: Q16 for
    the tanh) or, with out_frac None, by out_shift (the output layer)."""
    top = 2.0**w_frac
    wq = np.clip(np.round(w * 2.0 ** (w_frac - e)[:, None]), -top, top - 1)
    frac = w_frac - e + in_frac
    bq = np.round(b * 2.0**frac)
    if np.any(np.abs(bq) >= 2.0 ** (bias_bits - 1)):
        raise ValueError(f"a bias does not fit the accumulator's int{bias_bits} format")
    shift = frac - out_frac if out_frac is not None else np.full(len(b), out_shift)
    if np.any(shift < 1) or np.any(shift > 62):
        raise ValueError(f"weights outside the q15 formats (row shifts {shift.min()}.."
                         f"{shift.max()}): |w| up to {np.max(np.abs(w)):.3g}")
    return FixedLayer(wq.astype(np.int16 if w_frac == Q_H else np.int32),
                      bq.astype(np.int64 if bias_bits == 64 else np.int32),
                      shift.astype(np.uint8))


def _input_scaling(mean: np.ndarray, std: np.ndarray) -> tuple[np.ndarray, ...]:
    """(mean (14,) int32 in the input formats, multiplier (14,) int32, shift (14,) uint8):
    xn (Q20) = (raw - mean) * mul >> shift."""
    scales = np.asarray(INPUT_SCALES)
    mean_q = np.round(mean * scales)
    if np.any(np.abs(mean_q) >= 2**31):
        raise ValueError("an input mean does not fit its int32 format")
    f = 2.0**Q_XN / (std * scales)
    shift = np.floor(29 - np.log2(f)).astype(int)  # mul in [2^29, 2^30)
    mul = np.round(f * 2.0**shift)
    if np.any(shift < 1) or np.any(shift > 62):
        raise ValueError("input normalisation outside the fixed-point formats")
    return mean_q.astype(np.int32), mul.astype(np.int32), shift.astype(np.uint8)


def _us(seconds: float, what: str) -> int:
    us = round(seconds * 1e6)
    if abs(us - seconds * 1e6) > 1e-3:
        raise ValueError(f"{what} = {seconds} s is not a whole number of microseconds")
    return us


def quantize(art: PolicyArtifact) -> FixedPolicy:
    """The q15 tables of a tanh policy (ValueError when it does not fit the formats)."""
    if art.activation != "tanh":
        raise ValueError(f"the fixed-point variant needs tanh (bounded activations), "
                         f"not {art.activation}")
    w1, b1, w2, b2, w3, b3 = (np.asarray(a, dtype=float) for a in art.weights)
    n = art.hidden
    l1 = _layer(w1, b1, _exponents(w1, b1), Q_XN, 16, bias_bits=64, w_frac=Q_W1)
    l2 = _layer(w2, b2, _exponents(w2, b2), Q_H, 16)
    out_std = np.asarray(art.out_std, dtype=float)
    w3f = w3 * out_std[:, None]
    b3f = b3 * out_std + np.asarray(art.out_mean, dtype=float)
    e3 = _exponents(w3f, b3f)
    e3[1:] = e3[1:].max()  # the torques share a scale (turned into the body frame together)
    out_shift = math.ceil(math.log2(n + 1)) + 1  # |u| <= (n + 1) 2^e stays below 2^30
    l3 = _layer(w3f, b3f, e3, Q_H, None, out_shift)
    q_u = tuple(int(v) for v in (2 * Q_H - e3 - out_shift))
    mean_q, mul, shift = _input_scaling(np.asarray(art.in_mean, dtype=float),
                                        np.asarray(art.in_std, dtype=float))
    tanh = np.minimum(np.round(np.tanh(np.arange(TANH_STEPS + 1) / 64.0) * 2**15), 32767)
    dt_us = _us(art.dt, "dt")
    phase = None
    if art.phase is not None:
        phase = (_us(art.phase.start, "phase start"), _us(art.phase.period, "phase period"),
                 art.phase.repeats)
    return FixedPolicy(
        layers=(l1, l2, l3), q_u=(q_u[0], q_u[1], q_u[2]), in_mean=mean_q, in_mul=mul,
        in_shift=shift,
        r1=np.round(np.asarray(art.r1_mpc) * 2.0**Q_QUAT).astype(np.int32),
        qref=np.clip(np.round(np.asarray(art.x_mpc)[:, 6:10] * 2.0**15), -32768,
                     32767).astype(np.int16),
        tanh=tanh.astype(np.int16), dt_us=dt_us,
        duration_us=round(art.duration * 1e6), dt_recip_q30=round(2.0**30 / dt_us),
        phase_us=phase)
