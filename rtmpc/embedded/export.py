"""`rtmpc export-c`: a policy as dependency-free C99 with its check harness, in one folder.

The folder holds firmware/policy/ (the float32 and q15 policy code, the harness, the
Cortex-M start-up and linker scripts, the Makefile) beside the generated policy_data.{h,c}
and flight.bin, a lockstep flight of the NumPy runtime recorded for the harness to replay.
`make -C DIR check` builds and runs it on the host and under QEMU (docs/embedded.md).
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocol import REPO, PolicyArtifact, ReferenceArtifact
from rtmpc.embedded.codegen import write_policy_data
from rtmpc.embedded.quantize import quantize
from rtmpc.embedded.recording import record_flight, write_flight_bin

FIRMWARE = REPO / "firmware" / "policy"
"""The policy's C code and harness, copied into every export."""


@dataclass(frozen=True)
class Exported:
    """What an export wrote: the folder, the recorded rows and the flight's metrics."""

    out: Path
    rows: int
    metrics: dict[str, Any]


def write_sources(art: PolicyArtifact, out: Path) -> None:
    """The C of `art` into `out` (firmware/policy/ and policy_data.{h,c}, policy.json)
    without a recorded flight: enough for `make -C out lib`, not for its check."""
    if art.residual:  # the C runtime has no nominal table to take the network about
        raise ValueError(f"policy {art.name!r} is residual (meta.residual); the C export "
                         "supports networks that output the whole command only")
    fixed = quantize(art)
    out.mkdir(parents=True, exist_ok=True)
    for src in sorted(FIRMWARE.iterdir()):
        if src.is_file():
            shutil.copy2(src, out / src.name)
    write_policy_data(art, fixed, out)


def export_c(art: PolicyArtifact, ref: ReferenceArtifact, out: Path, *, seed: int = 0,
             scenario: str = "nominal") -> Exported:
    """Write the C export of `art` into `out`, with a flight of `ref` recorded for its check."""
    write_sources(art, out)
    rows, flight = record_flight(ref, art, seed=seed, scenario=scenario)
    write_flight_bin(out / "flight.bin", rows)
    return Exported(out, int(rows.shape[0]), flight.metrics)
