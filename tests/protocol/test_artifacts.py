"""Reference and policy artifacts (.npz + JSON metadata): round trips and malformed files."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import (
    MAX_FILE_BYTES,
    DecodeError,
    PolicyArtifact,
    ReferenceArtifact,
    decode_policy,
    decode_reference,
    load_policy,
    load_reference,
    save_policy,
    save_reference,
)

DT = 0.01
T = 51


def _states(rng: np.random.Generator, n: int) -> np.ndarray:
    x = rng.normal(size=(n, 13))
    x[:, 6:10] /= np.linalg.norm(x[:, 6:10], axis=1, keepdims=True)
    return x


def _reference(rng: np.random.Generator) -> ReferenceArtifact:
    t = DT * np.arange(T)
    return ReferenceArtifact(name="saccade_x", dt=DT, t=t, x=_states(rng, T),
                             u=rng.normal(size=(T, 3)), segments=((0.1, 0.3), (0.35, 0.5)),
                             plane="xz", flips=1, provenance={"tool": "rtmpc plan", "seed": 3})


def _policy(rng: np.random.Generator, n: int = 8) -> PolicyArtifact:
    t = DT * np.arange(T)
    r1 = rng.normal(size=(T, 3))
    r1 /= np.linalg.norm(r1, axis=1, keepdims=True)
    w = (rng.normal(size=(n, 14)), rng.normal(size=n), rng.normal(size=(n, n)),
         rng.normal(size=n), rng.normal(size=(3, n)), rng.normal(size=3))
    return PolicyArtifact(name="saccade_x", hidden=n, activation="tanh", weights=w,
                          in_mean=rng.normal(size=14), in_std=rng.uniform(0.1, 2, 14),
                          out_mean=rng.normal(size=3), out_std=rng.uniform(0.1, 2, 3), dt=DT,
                          t=t, x_mpc=_states(rng, T), u_mpc=rng.normal(size=(T, 3)),
                          xp_mpc=rng.normal(size=(T, 12)), dxp=rng.uniform(0.01, 1, 12),
                          r1_mpc=r1, provenance={"epochs": 10})


def _bytes_of(save: Any, art: Any, tmp: Path) -> bytes:
    p = tmp / "a.npz"
    save(p, art)
    return p.read_bytes()


def _npz(meta: Any, arrays: dict[str, Any], raw_meta: bytes | None = None) -> bytes:
    buf = io.BytesIO()
    blob = raw_meta if raw_meta is not None else json.dumps(meta).encode()
    np.savez(buf, __meta__=np.frombuffer(blob, dtype=np.uint8), **arrays)
    return buf.getvalue()


def _parts(data: bytes) -> tuple[dict[str, Any], dict[str, Any]]:
    with np.load(io.BytesIO(data)) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(arrays.pop("__meta__").tobytes())
    return meta, arrays


def _assert_reference_equal(a: ReferenceArtifact, b: ReferenceArtifact) -> None:
    assert (a.name, a.dt, a.segments, a.plane, a.flips, a.provenance) == (
        b.name, b.dt, b.segments, b.plane, b.flips, b.provenance)
    for k in ("t", "x", "u"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))


def test_reference_round_trip(tmp_path: Path, rng: np.random.Generator) -> None:
    ref = _reference(rng)
    save_reference(tmp_path / "sub" / "r.npz", ref)
    back = load_reference(tmp_path / "sub" / "r.npz")
    _assert_reference_equal(back, ref)
    assert back.duration == pytest.approx(0.5)
    assert not list((tmp_path / "sub").glob("*.tmp"))  # written atomically


def test_policy_round_trip(tmp_path: Path, rng: np.random.Generator) -> None:
    pol = _policy(rng, 16)
    save_policy(tmp_path / "p.npz", pol)
    back = load_policy(tmp_path / "p.npz")
    assert (back.name, back.hidden, back.activation, back.dt, back.provenance) == (
        pol.name, pol.hidden, pol.activation, pol.dt, pol.provenance)
    for a, b in zip(back.weights, pol.weights, strict=True):
        np.testing.assert_array_equal(a, b)
    for k in ("in_mean", "in_std", "out_mean", "out_std", "t", "x_mpc", "u_mpc", "xp_mpc",
              "dxp", "r1_mpc"):
        np.testing.assert_array_equal(getattr(back, k), getattr(pol, k))
    assert back.duration == pytest.approx(0.5)


@settings(max_examples=25, deadline=None, derandomize=True)
@given(st.integers(2, 40), st.sampled_from([1e-3, 0.01, 0.05]), st.sampled_from(["xy", "xz",
                                                                                 "yz", "xyz"]),
       st.integers(0, 100), st.integers(0, 2**32 - 1))
def test_reference_round_trip_property(n: int, dt: float, plane: str, flips: int,
                                       seed: int) -> None:
    rng = np.random.default_rng(seed)
    t = dt * np.arange(n)
    ref = ReferenceArtifact("r", dt, t, _states(rng, n), rng.normal(size=(n, 3)),
                            ((0.0, float(t[-1])),), plane, flips, {})
    meta = {"kind": "reference", "version": 1, "name": "r", "dt": dt, "plane": plane,
            "flips": flips, "segments": [[0.0, float(t[-1])]], "provenance": {}}
    data = _npz(meta, {"t": ref.t, "x": ref.x, "u": ref.u})
    _assert_reference_equal(decode_reference(data), ref)


def test_integer_and_float32_arrays_are_accepted(tmp_path: Path,
                                                 rng: np.random.Generator) -> None:
    meta, arrays = _parts(_bytes_of(save_reference, _reference(rng), tmp_path))
    arrays["u"] = arrays["u"].astype(np.float32)
    arrays["x"] = arrays["x"].astype(np.float32)
    back = decode_reference(_npz(meta, arrays))
    assert back.u.dtype == np.float64
    # a float32 quaternion is unit only to ~1e-7: the 1e-6 check still accepts it
    np.testing.assert_allclose(back.x, arrays["x"], rtol=0)


@pytest.mark.parametrize(("data", "reason"), [
    (b"", "malformed"), (b"not a zip file", "malformed"), (b"PK\x03\x04garbage", "malformed"),
    (bytes(100), "malformed"),
])
def test_not_an_artifact(data: bytes, reason: str) -> None:
    for decode in (decode_reference, decode_policy):
        with pytest.raises(DecodeError) as exc:
            decode(data)
        assert exc.value.reason == reason


def test_oversized() -> None:
    with pytest.raises(DecodeError) as exc:
        decode_reference(bytes(MAX_FILE_BYTES + 1))
    assert exc.value.reason == "oversized"


def test_zip_bomb_is_refused_before_decompressing() -> None:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for i in range(5):
            zf.writestr(f"a{i}.npy", bytes(60 * 1024 * 1024))
    data = buf.getvalue()
    assert len(data) < MAX_FILE_BYTES
    with pytest.raises(DecodeError) as exc:
        decode_reference(data)
    assert exc.value.reason == "oversized"


def test_truncated_file(tmp_path: Path, rng: np.random.Generator) -> None:
    data = _bytes_of(save_reference, _reference(rng), tmp_path)
    for cut in (1, 10, len(data) // 2, len(data) - 30):
        with pytest.raises(DecodeError) as exc:
            decode_reference(data[:-cut])
        assert exc.value.reason == "malformed"


def test_metadata_problems(tmp_path: Path, rng: np.random.Generator) -> None:
    meta, arrays = _parts(_bytes_of(save_reference, _reference(rng), tmp_path))
    cases: list[tuple[bytes, str]] = [
        (_npz(None, arrays, raw_meta=b"{not json"), "malformed"),
        (_npz(None, arrays, raw_meta=b"\xff\xfe"), "malformed"),
        (_npz([1, 2], arrays), "malformed"),
        (_npz({**meta, "kind": "policy"}, arrays), "wrong_type"),
        (_npz({**meta, "version": 2}, arrays), "wrong_version"),
        (_npz({**meta, "version": 1.0}, arrays), "wrong_version"),
        (_npz({**meta, "version": True}, arrays), "wrong_version"),
        (_npz({**meta, "name": ""}, arrays), "bad_field"),
        (_npz({**meta, "name": "x" * 65}, arrays), "bad_field"),
        (_npz({**meta, "name": 5}, arrays), "bad_field"),
        (_npz({**meta, "dt": 0.0}, arrays), "out_of_range"),
        (_npz({**meta, "dt": "0.01"}, arrays), "out_of_range"),
        (_npz({**meta, "dt": True}, arrays), "out_of_range"),
        (_npz({**meta, "dt": 10**400}, arrays), "out_of_range"),
        (_npz({**meta, "dt": 0.02}, arrays), "bad_field"),  # t does not advance by dt
        (_npz({**meta, "segments": []}, arrays), "bad_field"),
        (_npz({**meta, "segments": [[0.3, 0.1]]}, arrays), "bad_field"),
        (_npz({**meta, "segments": [[0.1, 0.9]]}, arrays), "bad_field"),
        (_npz({**meta, "segments": [[-0.1, 0.2]]}, arrays), "bad_field"),
        (_npz({**meta, "segments": [[0.1, True]]}, arrays), "bad_field"),
        (_npz({**meta, "segments": [[0.1, 0.2, 0.3]]}, arrays), "bad_field"),
        (_npz({**meta, "segments": [[0.1, 10**400]]}, arrays), "bad_field"),
        (_npz({**meta, "segments": "all"}, arrays), "bad_field"),
        (_npz({**meta, "plane": "xw"}, arrays), "bad_field"),
        (_npz({**meta, "plane": ["xz"]}, arrays), "bad_field"),
        (_npz({**meta, "flips": -1}, arrays), "bad_field"),
        (_npz({**meta, "flips": 1.0}, arrays), "bad_field"),
    ]
    no_meta = io.BytesIO()
    np.savez(no_meta, **arrays)
    cases.append((no_meta.getvalue(), "malformed"))
    for data, reason in cases:
        with pytest.raises(DecodeError) as exc:
            decode_reference(data)
        assert exc.value.reason == reason, (reason, exc.value)
    # a provenance that is not an object is dropped, not fatal
    assert decode_reference(_npz({**meta, "provenance": [1]}, arrays)).provenance == {}


def test_reference_array_problems(tmp_path: Path, rng: np.random.Generator) -> None:
    meta, arrays = _parts(_bytes_of(save_reference, _reference(rng), tmp_path))

    def with_array(key: str, value: np.ndarray | None) -> bytes:
        a = dict(arrays)
        if value is None:
            del a[key]
        else:
            a[key] = value
        return _npz(meta, a)

    x_nan = arrays["x"].copy()
    x_nan[3, 1] = np.nan
    u_inf = arrays["u"].copy()
    u_inf[0, 0] = np.inf
    x_q = arrays["x"].copy()
    x_q[5, 6:10] *= 1.01
    t_shift = arrays["t"] + 0.5
    cases = [
        (with_array("x", None), "missing_field"), (with_array("u", None), "missing_field"),
        (with_array("t", None), "missing_field"),
        (with_array("x", x_nan), "non_finite"), (with_array("u", u_inf), "non_finite"),
        (with_array("x", arrays["x"][:, :12]), "bad_shape"),
        (with_array("x", arrays["x"][:-1]), "bad_shape"),
        (with_array("u", arrays["u"].T), "bad_shape"),
        (with_array("t", arrays["t"][:1]), "bad_shape"),
        (with_array("t", arrays["t"][None, :]), "bad_shape"),
        (with_array("t", t_shift), "bad_field"),
        (with_array("x", x_q), "bad_field"),
        (with_array("u", arrays["u"].astype(np.complex128)), "bad_field"),
        (with_array("u", arrays["u"] > 0), "bad_field"),
        (with_array("u", np.array(["a", "b"])), "bad_field"),
    ]
    for data, reason in cases:
        with pytest.raises(DecodeError) as exc:
            decode_reference(data)
        assert exc.value.reason == reason, (reason, exc.value)


def test_member_that_is_not_an_array(tmp_path: Path, rng: np.random.Generator) -> None:
    """np.load hands back a zip member without the .npy header as raw bytes."""
    data = _bytes_of(save_reference, _reference(rng), tmp_path)
    buf = io.BytesIO(data)
    with zipfile.ZipFile(buf, "a") as zf:
        zf.writestr("notes.npy", b"plain text, not an array")
    with pytest.raises(DecodeError) as exc:
        decode_reference(buf.getvalue())
    assert exc.value.reason == "malformed"


def test_pickled_arrays_are_refused(tmp_path: Path, rng: np.random.Generator) -> None:
    meta, arrays = _parts(_bytes_of(save_reference, _reference(rng), tmp_path))
    buf = io.BytesIO()
    obj = np.empty(2, dtype=object)
    obj[:] = [{"a": 1}, None]
    np.savez(buf, __meta__=np.frombuffer(json.dumps(meta).encode(), np.uint8), extra=obj,
             **arrays)
    with pytest.raises(DecodeError) as exc:
        decode_reference(buf.getvalue())
    assert exc.value.reason == "malformed"


def test_policy_problems(tmp_path: Path, rng: np.random.Generator) -> None:
    meta, arrays = _parts(_bytes_of(save_policy, _policy(rng, 8), tmp_path))

    def case(meta_over: dict | None = None, **arr: np.ndarray | None) -> bytes:
        a = dict(arrays)
        for k, v in arr.items():
            if v is None:
                del a[k]
            else:
                a[k] = v
        return _npz({**meta, **(meta_over or {})}, a)

    r1 = arrays["r1_mpc"].copy()
    r1[2] *= 2
    xq = arrays["x_mpc"].copy()
    xq[0, 6:10] = 0
    cases = [
        (case({"kind": "reference"}), "wrong_type"),
        (case({"hidden": 16}), "bad_shape"),
        (case({"hidden": 0}), "bad_field"), (case({"hidden": 5000}), "bad_field"),
        (case({"hidden": 8.0}), "bad_field"), (case({"hidden": True}), "bad_field"),
        (case({"activation": "sigmoid"}), "bad_field"), (case({"activation": None}), "bad_field"),
        (case({"dt": 2.0}), "out_of_range"),
        (case(w2=arrays["w2"][:, :7]), "bad_shape"), (case(w1=arrays["w1"].T), "bad_shape"),
        (case(b3=arrays["b3"][:2]), "bad_shape"), (case(w3=None), "missing_field"),
        (case(in_std=np.zeros(14)), "bad_field"), (case(out_std=-np.ones(3)), "bad_field"),
        (case(in_mean=np.zeros(13)), "bad_shape"),
        (case(dxp=np.zeros(12)), "bad_field"), (case(dxp=np.ones(11)), "bad_shape"),
        (case(r1_mpc=r1), "bad_field"), (case(x_mpc=xq), "bad_field"),
        (case(xp_mpc=arrays["xp_mpc"][:, :11]), "bad_shape"),
        (case(u_mpc=arrays["u_mpc"][:-1]), "bad_shape"),
        (case(t=arrays["t"] * 2), "bad_field"),
        (case(b1=np.full(8, np.nan)), "non_finite"),
    ]
    for data, reason in cases:
        with pytest.raises(DecodeError) as exc:
            decode_policy(data)
        assert exc.value.reason == reason, (reason, exc.value)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(st.binary(max_size=1024))
def test_random_bytes_only_decode_error(blob: bytes) -> None:
    for decode in (decode_reference, decode_policy):
        try:
            decode(blob)
        except DecodeError:
            pass


@settings(max_examples=150, deadline=None, derandomize=True)
@given(st.data())
def test_mutated_artifacts_only_decode_error(data: st.DataObject) -> None:
    rng = np.random.default_rng(0)
    buf = io.BytesIO()
    ref = _reference(rng)
    meta = {"kind": "reference", "version": 1, "name": ref.name, "dt": ref.dt,
            "segments": [list(s) for s in ref.segments]}
    np.savez(buf, __meta__=np.frombuffer(json.dumps(meta).encode(), np.uint8), t=ref.t,
             x=ref.x, u=ref.u)
    blob = bytearray(buf.getvalue())
    for _ in range(data.draw(st.integers(1, 8))):
        i = data.draw(st.integers(0, len(blob) - 1))
        blob[i] = data.draw(st.integers(0, 255))
    for decode in (decode_reference, decode_policy):
        try:
            decode(bytes(blob))
        except DecodeError:
            pass
