"""C99 source of a policy's numbers: policy_data.h and policy_data.c for firmware/policy/.

The float32 tables are the artifact's weights, normalisation and reference tables rounded to
float32 (written as the shortest decimal that reads back to the same float32); the q15 tables
come from rtmpc.embedded.quantize. policy.json says what was exported; the library
carries the artifact's name and digest (policy_name, policy_digest) for the ctypes runtime
to check.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from flight_server.control.cpolicy import artifact_digest
from protocol import PolicyArtifact
from rtmpc.embedded.quantize import DEGENERATE_N2, FixedPolicy


def _f32(v: float) -> str:
    s = np.format_float_scientific(np.float32(v), unique=True, trim="-")
    return s + "f"


def _rows(values: Iterable[str], per_line: int = 8, indent: str = "    ") -> str:
    vals = list(values)
    lines = [", ".join(vals[i:i + per_line]) for i in range(0, len(vals), per_line)]
    return ",\n".join(indent + line for line in lines)


def _array(ctype: str, name: str, a: np.ndarray) -> str:
    """A const C array of a 1-D or 2-D numpy array (floats as float32)."""
    a = np.asarray(a)
    suffix = "LL" if ctype == "int64_t" else ""
    fmt = _f32 if ctype == "float" else (lambda v: f"{int(v)}{suffix}")
    dims = "".join(f"[{d}]" for d in a.shape)
    if a.ndim == 1:
        return f"const {ctype} {name}{dims} = {{\n{_rows(fmt(v) for v in a)}\n}};\n"
    body = ",\n".join("    {" + ", ".join(fmt(v) for v in row) + "}" for row in a)
    return f"const {ctype} {name}{dims} = {{\n{body}\n}};\n"


def _header(art: PolicyArtifact, fx: FixedPolicy) -> str:
    n, rows = art.hidden, int(np.asarray(art.t).size)
    ph = art.phase
    lines = [
        f"/* Numbers of policy {art.name!r} ({n} neurons per hidden layer), written by "
        "`rtmpc export-c`. */",
        "#ifndef POLICY_DATA_H", "#define POLICY_DATA_H", "", "#include <stdint.h>", "",
        f"#define PD_N {n}",
        f"#define PD_T {rows} /* rows of the reference tables, every PD_DT s */",
        f"#define PD_DT {_f32(art.dt)}",
        f"#define PD_DURATION {_f32(art.duration)}",
        f"#define PD_ALIGNED {1 if art.aligned else 0}",
        f"#define PD_PHASE {0 if ph is None else 1}",
    ]
    if ph is not None and fx.phase_us is not None:
        lines += [f"#define PD_PHASE_START {_f32(ph.start)}",
                  f"#define PD_PHASE_PERIOD {_f32(ph.period)}",
                  f"#define PD_PHASE_REPEATS {ph.repeats}",
                  f"#define PD_PHASE_START_US {fx.phase_us[0]}",
                  f"#define PD_PHASE_PERIOD_US {fx.phase_us[1]}"]
    lines += [
        f"#define PD_DT_US {fx.dt_us}",
        f"#define PD_DURATION_US {fx.duration_us}",
        f"#define PD_DT_RECIP_Q30 {fx.dt_recip_q30} /* 2^30 / PD_DT_US */",
        f"#define PQ_DEGENERATE_N2 {DEGENERATE_N2}LL /* (1e-6 in Q30)^2 */", "",
        "extern const float pd_w1[PD_N][14], pd_b1[PD_N], pd_w2[PD_N][PD_N], pd_b2[PD_N];",
        "extern const float pd_w3[3][PD_N], pd_b3[3];",
        "extern const float pd_in_mean[14], pd_in_inv_std[14], pd_out_mean[3], pd_out_std[3];",
        "extern const float pd_r1[PD_T][3], pd_qref[PD_T][4];", "",
        "extern const int32_t pq_w1[PD_N][14];",
        "extern const int16_t pq_w2[PD_N][PD_N], pq_w3[3][PD_N];",
        "extern const int64_t pq_b1[PD_N];",
        "extern const int32_t pq_b2[PD_N], pq_b3[3];",
        "extern const uint8_t pq_s1[PD_N], pq_s2[PD_N], pq_s3[3];",
        "extern const int32_t pq_in_mean[14], pq_in_mul[14];",
        "extern const uint8_t pq_in_shift[14];",
        "extern const int32_t pq_r1[PD_T][3];",
        "extern const int16_t pq_qref[PD_T][4], pq_tanh[513];", "",
        "/* what was exported: the artifact's name and flight_server.control.artifact_digest */",
        "extern const char policy_name[], policy_digest[65];", "", "#endif", ""]
    return "\n".join(lines)


def _source(art: PolicyArtifact, fx: FixedPolicy) -> str:
    w1, b1, w2, b2, w3, b3 = (np.asarray(a, dtype=float) for a in art.weights)
    l1, l2, l3 = fx.layers
    parts = [f"/* Numbers of policy {art.name!r}, written by `rtmpc export-c`. */\n"
             '#include "policy.h"\n#include "policy_data.h"\n',
             "/* float32 */",
             _array("float", "pd_w1", w1), _array("float", "pd_b1", b1),
             _array("float", "pd_w2", w2), _array("float", "pd_b2", b2),
             _array("float", "pd_w3", w3), _array("float", "pd_b3", b3),
             _array("float", "pd_in_mean", np.asarray(art.in_mean)),
             _array("float", "pd_in_inv_std", 1.0 / np.asarray(art.in_std)),
             _array("float", "pd_out_mean", np.asarray(art.out_mean)),
             _array("float", "pd_out_std", np.asarray(art.out_std)),
             _array("float", "pd_r1", np.asarray(art.r1_mpc)),
             _array("float", "pd_qref", np.asarray(art.x_mpc)[:, 6:10]),
             "/* q15 (formats: rtmpc/embedded/quantize.py, policy.h) */",
             _array("int8_t", "policy_q_u", np.asarray(fx.q_u)),
             _array("int32_t", "pq_w1", l1.w), _array("int64_t", "pq_b1", l1.b),
             _array("uint8_t", "pq_s1", l1.shift),
             _array("int16_t", "pq_w2", l2.w), _array("int32_t", "pq_b2", l2.b),
             _array("uint8_t", "pq_s2", l2.shift),
             _array("int16_t", "pq_w3", l3.w), _array("int32_t", "pq_b3", l3.b),
             _array("uint8_t", "pq_s3", l3.shift),
             _array("int32_t", "pq_in_mean", fx.in_mean),
             _array("int32_t", "pq_in_mul", fx.in_mul),
             _array("uint8_t", "pq_in_shift", fx.in_shift),
             _array("int32_t", "pq_r1", fx.r1), _array("int16_t", "pq_qref", fx.qref),
             _array("int16_t", "pq_tanh", fx.tanh),
             "/* identity (flight_server.control.CPolicy checks it against the artifact) */",
             f"const char policy_name[] = {json.dumps(art.name)};",
             f'const char policy_digest[65] = "{artifact_digest(art)}";\n']
    return "\n".join(parts)


def write_policy_data(art: PolicyArtifact, fx: FixedPolicy, out: Path) -> list[Path]:
    """Write policy_data.h, policy_data.c and policy.json into `out`; returns their paths."""
    out.mkdir(parents=True, exist_ok=True)
    files = {"policy_data.h": _header(art, fx), "policy_data.c": _source(art, fx),
             "policy.json": json.dumps({
                 "name": art.name, "hidden": art.hidden, "activation": art.activation,
                 "aligned": art.aligned, "phase": None if art.phase is None
                 else art.phase.as_json(), "dt": art.dt, "duration": art.duration,
                 "q_u": list(fx.q_u), "digest": artifact_digest(art)}) + "\n"}
    paths = []
    for name, text in files.items():
        (out / name).write_text(text)
        paths.append(out / name)
    return paths
