"""The exported C policy (`rtmpc export-c`) in the core's policy slot, through ctypes.

`CPolicy(lib, artifact, variant)` calls policy_f32 or policy_q15 of an export's host build
(`make -C DIR lib`: DIR/build/host/libpolicy.so) with the call of PolicyRuntime:
u = policy(p, v, q, omega, t, out) and `omega_nn` for the tube monitor, so the core flies the
code an MCU would run. The q15 variant gets its inputs rounded to the formats of
firmware/policy/policy.h. The library carries `policy_name` and `policy_digest` (the
artifact's `artifact_digest`, written by the export); a library whose digest is not the
artifact's is refused with a ConfigError.

`CPolicyConfig` is the server config's choice ([core] c_policy, c_policy_variant): a library,
an export folder, or a folder of export folders NAME/ (docs/embedded.md).
"""

from __future__ import annotations

import ctypes
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from protocol import ConfigError, PolicyArtifact

C_POLICY_VARIANTS = ("f32", "q15")
"""Variants of an export: float32, or integers only (q15)."""
LIBRARY = "libpolicy.so"
"""File name of an export's host library; `make -C DIR lib` builds DIR/build/host/LIBRARY."""
Q_P = 24
"""Fraction bits of p (m) and v (m/s) in the q15 variant's inputs (policy.h)."""
Q_QUAT = 30
"""Fraction bits of the quaternion components."""
Q_OMEGA = 20
"""Fraction bits of omega and omega_nn (rad/s)."""
T_SCALE = 1e6
"""The q15 variant's time input is an integer of microseconds."""
DIGEST_CHARS = 64


class PolicySlot(Protocol):
    """What the core calls of a policy runtime (PolicyRuntime, CPolicy)."""

    @property
    def omega_nn(self) -> np.ndarray: ...

    def __call__(self, p: np.ndarray, v: np.ndarray, q: np.ndarray, omega: np.ndarray,
                 t: float, out: np.ndarray | None = None) -> np.ndarray: ...


def artifact_digest(art: PolicyArtifact) -> str:
    """SHA-256 (64 hex characters) of what an export takes from `art`: the network, its
    normalisation, the reference tables (t, r1_mpc, the expert quaternion) and the time map."""
    h = hashlib.sha256()
    meta = {"name": art.name, "hidden": int(art.hidden), "activation": art.activation,
            "aligned": bool(art.aligned), "dt": float(art.dt),
            "phase": None if art.phase is None else art.phase.as_json()}
    h.update(json.dumps(meta, sort_keys=True).encode())
    arrays = (*art.weights, art.in_mean, art.in_std, art.out_mean, art.out_std, art.t,
              art.r1_mpc, np.asarray(art.x_mpc)[:, 6:10])
    for a in arrays:
        a = np.ascontiguousarray(a, dtype="<f8")
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def library_identity(lib: Path) -> tuple[str, str]:
    """(policy_name, policy_digest) a library was exported with (ConfigError when it cannot
    be loaded or carries neither)."""
    try:
        dll = ctypes.CDLL(str(lib.resolve()))  # a path: dlopen searches no directories
    except OSError as exc:
        raise ConfigError(f"C policy {lib}: cannot load: {exc}") from exc
    try:
        name = ctypes.string_at(ctypes.addressof(ctypes.c_char.in_dll(dll, "policy_name")))
        digest = ctypes.string_at(
            ctypes.addressof(ctypes.c_char.in_dll(dll, "policy_digest")), DIGEST_CHARS)
    except ValueError as exc:
        raise ConfigError(f"C policy {lib}: no policy_name / policy_digest (exported by an "
                          f"older `rtmpc export-c`: export it again)") from exc
    return name.decode(errors="replace"), digest.decode(errors="replace")


class CPolicy:
    """A policy slot backed by the exported C (variant "f32" or "q15") of `artifact`."""

    def __init__(self, lib: Path, artifact: PolicyArtifact, variant: str = "f32") -> None:
        if variant not in C_POLICY_VARIANTS:
            raise ConfigError(f"C policy variant must be one of {', '.join(C_POLICY_VARIANTS)}, "
                              f"got {variant!r}")
        lib = Path(lib)
        if not lib.is_file():
            raise ConfigError(f"C policy library {lib} does not exist")
        name, digest = library_identity(lib)
        if name != artifact.name or digest != artifact_digest(artifact):
            raise ConfigError(f"C policy {lib} was exported from another artifact (policy "
                              f"{name!r}, digest {digest[:12]}) than the one loaded for "
                              f"{artifact.name!r} (digest {artifact_digest(artifact)[:12]}, "
                              f"{artifact.hidden} neurons): export it again")
        if artifact.residual:  # (a library exported from its arrays, not from it: the
            # export refuses a residual artifact, and the digest does not see the flag)
            raise ConfigError(f"policy {artifact.name!r} is residual (meta.residual): the C "
                              "policy supports networks that output the whole command only")
        self.name = artifact.name
        self.variant = variant
        self.library = lib
        self.duration = float(artifact.t[-1])
        self._lib = ctypes.CDLL(str(lib.resolve()))
        self.omega_nn = np.zeros(3)
        ctype: Any = ctypes.c_float if variant == "f32" else ctypes.c_int32
        self._x = (ctype * 14)()
        self._u = (ctype * 3)()
        self._w = (ctype * 3)()
        # numpy views of the C buffers: a call converts into them without allocating
        dtype = np.float32 if variant == "f32" else np.int32
        self._xv = np.frombuffer(self._x, dtype=dtype)
        self._uv = np.frombuffer(self._u, dtype=dtype)
        self._wv = np.frombuffer(self._w, dtype=dtype)
        self._fn = self._lib.policy_f32 if variant == "f32" else self._lib.policy_q15
        self._fn.restype = None
        self._fn.argtypes = (ctypes.c_void_p,) * 3
        self._args = tuple(ctypes.addressof(b) for b in (self._x, self._u, self._w))
        self._u_scale = np.ones(3)
        self._w_scale = 1.0
        if variant == "q15":
            q_u = (ctypes.c_int8 * 3).in_dll(self._lib, "policy_q_u")
            self._u_scale = np.array([2.0 ** -int(q_u[k]) for k in range(3)])
            self._w_scale = 2.0**-Q_OMEGA
        self._scales = np.array([2.0**Q_P] * 6 + [2.0**Q_QUAT] * 4 + [2.0**Q_OMEGA] * 3
                                + [T_SCALE])
        self._raw = np.zeros(14)

    def __call__(self, p: np.ndarray, v: np.ndarray, q: np.ndarray, omega: np.ndarray,
                 t: float, out: np.ndarray | None = None) -> np.ndarray:
        """u = [F, tau_x, tau_y] (3,) (N, N m) for p, v (m, m/s, world), q (4,), omega (3,)
        rad/s body and trajectory time t (s), as PolicyRuntime.__call__."""
        raw = self._raw
        raw[0:3] = p
        raw[3:6] = v
        raw[6:10] = q
        raw[10:13] = omega
        raw[13] = t
        if self.variant == "f32":
            self._xv[:] = raw   # rounded to the nearest float32
        else:
            np.multiply(raw, self._scales, out=raw)
            np.rint(raw, out=raw)
            np.clip(raw, -2.0**31, 2.0**31 - 1, out=raw)
            self._xv[:] = raw
        self._fn(*self._args)
        np.multiply(self._wv, self._w_scale, out=self.omega_nn)
        if out is None:
            out = np.empty(3)
        np.multiply(self._uv, self._u_scale, out=out)
        return out


@dataclass(frozen=True)
class CPolicyConfig:
    """The server's C policy choice. path: None (off: the NumPy runtime), a library file,
    an export folder (policy.json beside build/host/libpolicy.so or libpolicy.so), or a
    folder of export folders NAME/ (trajectory NAME flies NAME/'s library; trajectories
    without one fly the NumPy runtime). variant: "f32" or "q15"."""

    path: Path | None = None
    variant: str = "f32"

    def __post_init__(self) -> None:
        if self.variant not in C_POLICY_VARIANTS:
            raise ConfigError(f"c_policy_variant must be one of {', '.join(C_POLICY_VARIANTS)}, "
                              f"got {self.variant!r}")

    @property
    def enabled(self) -> bool:
        return self.path is not None

    def libraries(self) -> dict[str, Path]:
        """{policy name: library} (ConfigError when the path is missing, an export folder
        has no built library, or a folder holds none)."""
        if self.path is None:
            return {}
        path = self.path
        if path.is_file():
            return {library_identity(path)[0]: path}
        if not path.is_dir():
            raise ConfigError(f"c_policy {path} does not exist")
        if (path / "policy.json").is_file():
            lib = _export_library(path)
            return {library_identity(lib)[0]: lib}
        libs = {}
        for sub in sorted(p for p in path.iterdir() if (p / "policy.json").is_file()):
            if _exported_name(sub) != sub.name:   # an alternative (saccade_h8/ of 'saccade')
                continue
            lib = _export_library(sub)
            name = library_identity(lib)[0]
            if name != sub.name:
                raise ConfigError(f"c_policy {lib} is policy {name!r}, not {sub.name!r} as "
                                  f"{sub / 'policy.json'} says: build it again")
            libs[name] = lib
        if not libs:
            raise ConfigError(f"c_policy {path}: no export folder NAME/ holding policy NAME's "
                              f"{LIBRARY} (rtmpc export-c, then make -C DIR lib)")
        return libs

    def runtimes(self, policies: dict[str, PolicyArtifact],
                 libraries: dict[str, Path] | None = None) -> dict[str, CPolicy]:
        """The C runtime of every loaded policy that has a library (`libraries`, default
        `self.libraries()`), each checked against its artifact (ConfigError for a library
        of a policy not loaded or of another artifact)."""
        out = {}
        libs = self.libraries() if libraries is None else libraries
        for name, lib in libs.items():
            art = policies.get(name)
            if art is None:
                raise ConfigError(f"c_policy {lib} is policy {name!r}, which is not loaded "
                                  f"(loaded: {', '.join(sorted(policies)) or 'none'})")
            out[name] = CPolicy(lib, art, self.variant)
        return out


def _exported_name(folder: Path) -> str | None:
    """The policy name an export folder's policy.json records (None when unreadable)."""
    try:
        name = json.loads((folder / "policy.json").read_text()).get("name")
    except (OSError, ValueError, AttributeError):
        return None
    return name if isinstance(name, str) else None


def _export_library(folder: Path) -> Path:
    """The host library of an export folder (ConfigError when it was not built)."""
    for lib in (folder / "build" / "host" / LIBRARY, folder / LIBRARY):
        if lib.is_file():
            return lib
    raise ConfigError(f"c_policy {folder}: no {LIBRARY} (build it: make -C {folder} lib)")
