"""Reference and policy artifacts: `.npz` files (no pickles) with a JSON metadata record.

Reference artifact (written by `rtmpc plan`, one per library trajectory, in references/):
  meta: {"kind": "reference", "version": 1, "name", "dt", "plane", "flips", "segments",
         "provenance"}
  t (T,) s from the start; x (T, 13) reference states; u (T, 3) reference inputs.
  segments: list of [t_start, t_end] (s) of the maneuver (metrics are taken over them).

Policy artifact (written by `rtmpc train`, in policies/):
  meta: {"kind": "policy", "version": 1, "name", "hidden", "activation", "dt",
         "duration", "provenance"}
  w1 (n, 14), b1 (n,), w2 (n, n), b2 (n,), w3 (3, n), b3 (3,)
  in_mean, in_std (14,): input x = [p, v, q, omega, t] normalised as (x - mean) / std;
  out_mean, out_std (3,): output u = out_mean + out_std * y, u = [F, tau_x, tau_y];
  t (T,) s; x_mpc (T, 13), u_mpc (T, 3): the expert's nominal trajectory;
  xp_mpc (T, 12): tube centre in x' = [p, v, theta, omega_nn]; dxp (12,): tube half-width;
  r1_mpc (T, 3): body x-axis of x_mpc in the world frame (frame alignment).
  meta.phase (version 2 only): {"start", "period", "repeats"}, the network's time input of a
  trajectory made of identical repeated blocks (PhaseMap); absent: the time input is t. A
  policy with a phase map is written as version 2 (one without as version 1), so a reader
  that knows only version 1 refuses it instead of flying it with the wrong time input.
  meta.aligned (version 3 only, always false): the network's attitude and rate inputs are the
  body's own (q in x_mpc's hemisphere, omega in the body frame) and its torques body torques,
  without the frame alignment onto r1_mpc (flight_server.alignment) every other policy gets.
  Such a policy is written as version 3 (with or without a phase map), so an older reader
  refuses it instead of aligning its inputs.
  meta.residual (version 4 only, always true): the network is residual to the expert's
  nominal, `nominal_rows`: its position and velocity inputs are p - p_mpc(s), v - v_mpc(s)
  and its output is added to u_mpc(s), s the network's time input (t or its phase image),
  x_mpc and u_mpc interpolated linearly on t and held at the ends. With or without a phase
  map and frame alignment (meta.aligned false may come with it); version 4, so an older
  reader refuses it instead of flying the residual as the whole command.
  meta.anchored (version 5 only, always true; meta.residual true with it): the network is
  residual to the expert's tangential predictor, the law its augmented labels come from: its
  output is added to u_mpc(s) + K(s) (z - x_mpc(s)), z = [p, v, q, omega] its (aligned)
  state input (13), K (T, 3, 13) the expert's sensitivity on the grid t (array k_mpc; 0
  where the expert has none), interpolated like x_mpc (`nominal_rows` of `residual_table`
  with K). Version 5, so an older reader refuses it instead of leaving the law out.
"""

from __future__ import annotations

import io
import json
import math
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocol.errors import DecodeError

VERSION = 1
POLICY_VERSIONS = (1, 2, 3, 4, 5)  # 2: meta.phase; 3: not aligned; 4: residual; 5: anchored
ANCHOR_COLUMNS = 9 + 13 + 39
"""Width of an anchored network's nominal table: [p, v, u | x_mpc (13) | K (3 x 13)]."""
MAX_FILE_BYTES = 64 * 1024 * 1024
MAX_SAMPLES = 2_000_000
ACTIVATIONS = ("tanh", "relu")


@dataclass(frozen=True)
class ReferenceArtifact:
    name: str
    dt: float
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    segments: tuple[tuple[float, float], ...]
    plane: str = "xz"
    flips: int = 0
    provenance: dict[str, Any] = field(default_factory=dict)

    @property
    def duration(self) -> float:
        return float(self.t[-1])


@dataclass(frozen=True)
class PhaseMap:
    """The network's time input of a trajectory whose block [start, start + period) (s) is
    repeated `repeats` (>= 2) times back to back: every repeat is mapped onto the first,
    t_nn = t - m period with m = min(floor((t - start) / period), repeats - 1) for t >= start
    (m = 0 before), so what follows the last repeat continues from the first one's end."""

    start: float
    period: float
    repeats: int

    def __post_init__(self) -> None:
        if not (math.isfinite(self.start) and self.start >= 0.0):
            raise ValueError(f"phase start must be >= 0 s, got {self.start}")
        if not (math.isfinite(self.period) and self.period > 0.0):
            raise ValueError(f"phase period must be > 0 s, got {self.period}")
        if isinstance(self.repeats, bool) or not isinstance(self.repeats, int) \
                or self.repeats < 2:
            raise ValueError(f"phase repeats must be an integer >= 2, got {self.repeats!r}")

    def __call__(self, t: float) -> float:
        """t_nn (s) of trajectory time t (s)."""
        if t < self.start + self.period:
            return t
        m = min(int((t - self.start) / self.period), self.repeats - 1)
        return t - m * self.period

    def array(self, t: np.ndarray) -> np.ndarray:
        """t_nn (N,) of trajectory times t (N,), s."""
        t = np.asarray(t, dtype=float)
        m = np.clip(np.floor((t - self.start) / self.period), 0, self.repeats - 1)
        return t - m * self.period

    def as_json(self) -> dict[str, float | int]:
        return {"start": self.start, "period": self.period, "repeats": self.repeats}


@dataclass(frozen=True)
class PolicyArtifact:
    name: str
    hidden: int
    activation: str
    weights: tuple[np.ndarray, ...]  # w1, b1, w2, b2, w3, b3
    in_mean: np.ndarray
    in_std: np.ndarray
    out_mean: np.ndarray
    out_std: np.ndarray
    dt: float
    t: np.ndarray
    x_mpc: np.ndarray
    u_mpc: np.ndarray
    xp_mpc: np.ndarray
    dxp: np.ndarray
    r1_mpc: np.ndarray
    provenance: dict[str, Any] = field(default_factory=dict)
    phase: PhaseMap | None = None
    aligned: bool = True
    residual: bool = False
    k_mpc: np.ndarray | None = None
    """(T, 3, 13) the expert's sensitivity of an anchored network (meta.anchored), else None."""

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    @property
    def anchored(self) -> bool:
        return self.k_mpc is not None

    @property
    def nominal_table(self) -> np.ndarray:
        """(T, 9) rows [p_mpc, v_mpc, u_mpc] a residual network is taken about; (T, 61)
        with [x_mpc, K] after them for an anchored one (`residual_table`)."""
        return residual_table(self.x_mpc, self.u_mpc, self.k_mpc)


def residual_table(x_mpc: np.ndarray, u_mpc: np.ndarray,
                   k_mpc: np.ndarray | None = None) -> np.ndarray:
    """(T, 9) rows [p, v (m, m/s), u = F, tau_x, tau_y] of x_mpc (T, 13), u_mpc (T, 3);
    with k_mpc (T, 3, 13) (T, 61): [p, v, u, x_mpc (13), K row-major (39)], NaN in K as 0."""
    x = np.asarray(x_mpc, dtype=float)
    cols = [x[:, 0:6], np.asarray(u_mpc, dtype=float)]
    if k_mpc is not None:
        k = np.nan_to_num(np.asarray(k_mpc, dtype=float), nan=0.0)
        cols += [x, k.reshape(x.shape[0], 39)]
    return np.ascontiguousarray(np.concatenate(cols, axis=1))


def anchor_command(rows: np.ndarray, z: np.ndarray) -> np.ndarray:
    """The anchor u_mpc + K (z - x_mpc) (N, 3) of nominal rows (N, 9 or 61) at states z
    (N, 13); u_mpc alone for a 9-column (plain residual) table."""
    u = np.array(rows[:, 6:9], dtype=float)
    if rows.shape[1] >= ANCHOR_COLUMNS:
        k = rows[:, 22:61].reshape(-1, 3, 13)
        u += np.einsum("nij,nj->ni", k, z[:, 0:13] - rows[:, 9:22])
    return u


def nominal_rows(table: np.ndarray, dt: float, s: np.ndarray) -> np.ndarray:
    """Rows of `table` (T, k) on the grid dt * arange(T) at times s (N,) s, linear between
    grid points and held beyond the ends: (N, k). The runtime evaluates the same formula."""
    last = table.shape[0] - 1
    sc = np.maximum(np.asarray(s, dtype=float), 0.0) / dt
    i = np.minimum(sc.astype(np.int64), last)
    a = np.where(i >= last, 0.0, sc - i)[:, None]
    j = np.minimum(i + 1, last)
    return table[i] + a * (table[j] - table[i])


def _save(path: str | Path, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    buf = io.BytesIO()
    blob = np.frombuffer(json.dumps(meta, sort_keys=True).encode(), dtype=np.uint8)
    payload: dict[str, Any] = {k: np.asarray(v, dtype=np.float64) for k, v in arrays.items()}
    np.savez_compressed(buf, __meta__=blob, **payload)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(p.suffix + ".tmp")
    tmp.write_bytes(buf.getvalue())
    tmp.replace(p)


def _load(data: bytes, kind: str) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    if len(data) > MAX_FILE_BYTES:
        raise DecodeError("oversized", f"{len(data)} bytes")
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            total = sum(i.file_size for i in zf.infolist())
            if total > 4 * MAX_FILE_BYTES:
                raise DecodeError("oversized", f"{total} bytes uncompressed")
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
    except DecodeError:
        raise
    except Exception as exc:  # zipfile / numpy raise many types on corrupt input
        raise DecodeError("malformed", f"not an npz artifact: {type(exc).__name__}") from exc
    if "__meta__" not in arrays:
        raise DecodeError("malformed", "no metadata record")
    for k, a in arrays.items():
        if not isinstance(a, np.ndarray):  # np.load returns a member that is not .npy as bytes
            raise DecodeError("malformed", f"member {k} is not an .npy array")
    try:
        meta = json.loads(arrays.pop("__meta__").astype(np.uint8).tobytes().decode())
    except Exception as exc:
        raise DecodeError("malformed", "metadata is not JSON") from exc
    if not isinstance(meta, dict):
        raise DecodeError("malformed", "metadata must be an object")
    if meta.get("kind") != kind:
        raise DecodeError("wrong_type", f"expected a {kind} artifact, got {meta.get('kind')!r}")
    versions = POLICY_VERSIONS if kind == "policy" else (VERSION,)
    if type(meta.get("version")) is not int or meta.get("version") not in versions:
        raise DecodeError("wrong_version", f"version {meta.get('version')!r}")
    for k, a in arrays.items():
        if a.dtype.kind not in "fiu":
            raise DecodeError("bad_field", f"array {k} has dtype {a.dtype}")
        if not np.all(np.isfinite(a)):
            raise DecodeError("non_finite", f"array {k}")
    return meta, {k: a.astype(np.float64) for k, a in arrays.items()}


def _arr(arrays: dict[str, np.ndarray], key: str, shape: tuple[int | None, ...]) -> np.ndarray:
    if key not in arrays:
        raise DecodeError("missing_field", f"array {key}")
    a = arrays[key]
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape,
                                                                            strict=True)):
        raise DecodeError("bad_shape", f"array {key} has shape {a.shape}, expected {shape}")
    return a


def _meta_str(meta: dict[str, Any], key: str, maxlen: int = 64) -> str:
    v = meta.get(key)
    if not isinstance(v, str) or not v or len(v) > maxlen:
        raise DecodeError("bad_field", f"meta.{key} must be a non-empty string")
    return v


def _meta_float(meta: dict[str, Any], key: str, lo: float, hi: float) -> float:
    v = meta.get(key)
    if isinstance(v, bool) or not isinstance(v, int | float) or not lo <= v <= hi:
        raise DecodeError("out_of_range", f"meta.{key}={v!r} outside [{lo}, {hi}]")
    return float(v)


def _check_time(t: np.ndarray, dt: float) -> None:
    if t.size < 2 or t.size > MAX_SAMPLES:
        raise DecodeError("bad_shape", f"{t.size} samples")
    if abs(t[0]) > 1e-9 or np.any(np.abs(np.diff(t) - dt) > 1e-6):
        raise DecodeError("bad_field", "t must start at 0 and advance by dt")


def _check_quats(x: np.ndarray) -> None:
    n = np.linalg.norm(x[:, 6:10], axis=1)
    if np.any(np.abs(n - 1.0) > 1e-6):
        raise DecodeError("bad_field", "state quaternions are not unit")


def save_reference(path: str | Path, ref: ReferenceArtifact) -> None:
    meta = {"kind": "reference", "version": VERSION, "name": ref.name, "dt": ref.dt,
            "plane": ref.plane, "flips": ref.flips,
            "segments": [list(s) for s in ref.segments], "provenance": ref.provenance}
    _save(path, meta, {"t": ref.t, "x": ref.x, "u": ref.u})


def decode_reference(data: bytes) -> ReferenceArtifact:
    meta, arrays = _load(data, "reference")
    name = _meta_str(meta, "name")
    dt = _meta_float(meta, "dt", 1e-5, 1.0)
    t = _arr(arrays, "t", (None,))
    _check_time(t, dt)
    x = _arr(arrays, "x", (t.size, 13))
    u = _arr(arrays, "u", (t.size, 3))
    _check_quats(x)
    segs = meta.get("segments")
    if not isinstance(segs, list) or not segs:
        raise DecodeError("bad_field", "meta.segments must be a non-empty list")
    segments = []
    t_end = float(t[-1])  # a Python float: compares exactly with any JSON integer
    for s in segs:
        if (not isinstance(s, list) or len(s) != 2
                or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in s)
                or not 0.0 <= s[0] < s[1] <= t_end + 1e-9):
            raise DecodeError("bad_field", f"segment {s!r} not within [0, {t_end}]")
        segments.append((float(s[0]), float(s[1])))
    plane = meta.get("plane", "xz")
    if plane not in ("xy", "xz", "yz", "xyz"):
        raise DecodeError("bad_field", f"plane {plane!r}")
    flips = meta.get("flips", 0)
    if isinstance(flips, bool) or not isinstance(flips, int) or not 0 <= flips <= 100:
        raise DecodeError("bad_field", f"flips {flips!r}")
    prov = meta.get("provenance", {})
    return ReferenceArtifact(name, dt, t, x, u, tuple(segments), plane, flips,
                             prov if isinstance(prov, dict) else {})


def load_reference(path: str | Path) -> ReferenceArtifact:
    return decode_reference(Path(path).read_bytes())


def save_policy(path: str | Path, pol: PolicyArtifact) -> None:
    version = (5 if pol.anchored else 4 if pol.residual else 3 if not pol.aligned
               else VERSION if pol.phase is None else 2)
    meta = {"kind": "policy", "version": version,
            "name": pol.name, "hidden": pol.hidden,
            "activation": pol.activation, "dt": pol.dt, "duration": pol.duration,
            "provenance": pol.provenance}
    if pol.phase is not None:
        meta["phase"] = pol.phase.as_json()
    if not pol.aligned:
        meta["aligned"] = False
    if pol.residual:
        meta["residual"] = True
    arrays: dict[str, Any] = {}
    if pol.k_mpc is not None:
        if not pol.residual:
            raise ValueError(f"policy {pol.name!r}: an anchored network is residual")
        meta["anchored"] = True
        arrays["k_mpc"] = np.nan_to_num(np.asarray(pol.k_mpc, dtype=float), nan=0.0)
    w1, b1, w2, b2, w3, b3 = pol.weights
    _save(path, meta, {"w1": w1, "b1": b1, "w2": w2, "b2": b2, "w3": w3, "b3": b3,
                       "in_mean": pol.in_mean, "in_std": pol.in_std,
                       "out_mean": pol.out_mean, "out_std": pol.out_std, "t": pol.t,
                       "x_mpc": pol.x_mpc, "u_mpc": pol.u_mpc, "xp_mpc": pol.xp_mpc,
                       "dxp": pol.dxp, "r1_mpc": pol.r1_mpc, **arrays})


def decode_policy(data: bytes) -> PolicyArtifact:
    meta, arrays = _load(data, "policy")
    name = _meta_str(meta, "name")
    hidden = meta.get("hidden")
    if isinstance(hidden, bool) or not isinstance(hidden, int) or not 1 <= hidden <= 4096:
        raise DecodeError("bad_field", f"meta.hidden={hidden!r}")
    act = meta.get("activation")
    if act not in ACTIVATIONS:
        raise DecodeError("bad_field", f"meta.activation={act!r}")
    dt = _meta_float(meta, "dt", 1e-5, 1.0)
    n = hidden
    weights = (
        _arr(arrays, "w1", (n, 14)), _arr(arrays, "b1", (n,)),
        _arr(arrays, "w2", (n, n)), _arr(arrays, "b2", (n,)),
        _arr(arrays, "w3", (3, n)), _arr(arrays, "b3", (3,)),
    )
    in_std = _arr(arrays, "in_std", (14,))
    out_std = _arr(arrays, "out_std", (3,))
    if np.any(in_std <= 0) or np.any(out_std <= 0):
        raise DecodeError("bad_field", "normalisation std must be > 0")
    t = _arr(arrays, "t", (None,))
    _check_time(t, dt)
    x_mpc = _arr(arrays, "x_mpc", (t.size, 13))
    _check_quats(x_mpc)
    dxp = _arr(arrays, "dxp", (12,))
    if np.any(dxp <= 0):
        raise DecodeError("bad_field", "tube half-widths must be > 0")
    r1 = _arr(arrays, "r1_mpc", (t.size, 3))
    if np.any(np.abs(np.linalg.norm(r1, axis=1) - 1.0) > 1e-6):
        raise DecodeError("bad_field", "r1_mpc rows must be unit vectors")
    prov = meta.get("provenance", {})
    phase = _phase(meta, float(t[-1]))
    aligned = meta.get("aligned", True)
    residual = meta.get("residual", False)
    if (meta["version"] in (4, 5)) != (residual is True):
        raise DecodeError("bad_field", "meta.residual (true) comes with version 4 or 5 and "
                          f"only with them, got {residual!r} in version {meta['version']}")
    anchored = meta.get("anchored", False)
    if (meta["version"] == 5) != (anchored is True):
        raise DecodeError("bad_field", "meta.anchored (true) comes with version 5 and only "
                          f"with it, got {anchored!r} in version {meta['version']}")
    k_mpc = _arr(arrays, "k_mpc", (t.size, 3, 13)) if anchored else None
    # version 3: body inputs only; versions 4, 5: either; versions 1 and 2: aligned only
    allowed = {3: (False,), 4: (True, False), 5: (True, False)}.get(meta["version"], (True,))
    if not isinstance(aligned, bool) or aligned not in allowed:
        raise DecodeError("bad_field", "meta.aligned (false) comes with version 3 or 4 and "
                          f"only with them, got {aligned!r} in version {meta['version']}")
    return PolicyArtifact(
        name=name, hidden=n, activation=act, weights=weights,
        in_mean=_arr(arrays, "in_mean", (14,)), in_std=in_std,
        out_mean=_arr(arrays, "out_mean", (3,)), out_std=out_std, dt=dt, t=t,
        x_mpc=x_mpc, u_mpc=_arr(arrays, "u_mpc", (t.size, 3)),
        xp_mpc=_arr(arrays, "xp_mpc", (t.size, 12)), dxp=dxp, r1_mpc=r1,
        provenance=prov if isinstance(prov, dict) else {}, phase=phase, aligned=aligned,
        residual=residual, k_mpc=k_mpc,
    )


def _phase(meta: dict[str, Any], duration: float) -> PhaseMap | None:
    """meta.phase as a PhaseMap (None when absent), starting within the duration (s); a
    version 2 policy has one, a version 1 policy none, a version 3 or 4 policy either."""
    ph = meta.get("phase")
    if meta["version"] not in (3, 4, 5) and (ph is not None) != (meta["version"] == 2):
        raise DecodeError("bad_field",
                          "meta.phase comes with version 2 (or 3, 4) and only with it")
    if ph is None:
        return None
    if not isinstance(ph, dict) or set(ph) != {"start", "period", "repeats"}:
        raise DecodeError("bad_field", "meta.phase must be {start, period, repeats}")
    try:
        return PhaseMap(_meta_float(ph, "start", 0.0, duration),
                        _meta_float(ph, "period", 1e-3, duration), ph["repeats"])
    except ValueError as exc:
        raise DecodeError("bad_field", f"meta.phase: {exc}") from exc


def load_policy(path: str | Path) -> PolicyArtifact:
    return decode_policy(Path(path).read_bytes())
