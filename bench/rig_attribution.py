"""Which of a held-out rig's differences fails a policy: each drawn parameter put back in turn.

Diagnosis of a held-out failure, after the evaluation (never for choosing what is trained or
shipped). The rig `rtmpc heldout` flew (held-out rig 1000+K of the nominal family, with its
held-out emulator seed: hil.seeds) is written out as a scenario of its drawn values; the
shipped policy of TRAJ flies it in lockstep with the tube monitor off (the whole maneuver
flies), then the same rig with one drawn parameter back at its nominal value, for each of
the family's parameters. Printed: the RMS position of each (cm), largest improvement first.

    .venv/bin/python bench/rig_attribution.py --trajectory repeated_saccade --heldout 246
        [--scenario nominal] [--workers 2]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from rig_sensitivity import _toml as toml_value  # noqa: E402  (bench/, the TOML of a value)

from hil.evaluate import fly  # noqa: E402
from hil.seeds import HELDOUT_RIGS, HELDOUT_SEEDS, check_heldout  # noqa: E402
from plant_emulator import load_scenario, write_derived  # noqa: E402
from protocol import load_policy, load_reference  # noqa: E402


def _toml(v: Any) -> str:
    return toml_value(tuple(v) if isinstance(v, list) else v)


def write_scenario(path: Path, base: str, values: dict[str, Any], skip: str | None) -> Path:
    """A scenario file extending `base` with every drawn value but `skip` (section.key)."""
    tables: dict[str, dict[str, object]] = {}
    for name, v in values.items():
        if name != skip:
            section, key = name.split(".", 1)
            tables.setdefault(section, {})[key] = v
    return write_derived(path, base, "attribution",
                         f"a drawn rig{' without ' + skip if skip else ''}", tables)


def flight(traj: str, base: str, values: dict[str, Any], skip: str | None,
           seed: int) -> tuple[float, bool]:
    """RMS position (cm) and success of one tube-off flight of the drawn rig without `skip`."""
    with tempfile.TemporaryDirectory() as d:
        path = write_scenario(Path(d) / "attribution.toml", base, values, skip)
        ref = load_reference(REPO / "references" / f"{traj}.npz")
        pol = load_policy(REPO / "policies" / f"{traj}.npz")
        m = fly(ref, policy=pol, scenario=str(path), seed=seed, tube=False).metrics
    return float(m["rms_position_cm"]), bool(m["success"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trajectory", required=True)
    ap.add_argument("--heldout", type=int, required=True, metavar="K",
                    help="held-out rig 1000+K with its held-out emulator seed")
    ap.add_argument("--scenario", default="nominal")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    rig, seed = HELDOUT_RIGS[a.heldout], HELDOUT_SEEDS[a.heldout]
    check_heldout(rig, seed)
    sc = load_scenario(a.scenario, rig_seed=rig)
    if sc.rig is None:
        ap.error(f"scenario {a.scenario!r} declares no rig family")
    values = sc.rig.as_dict()["values"]
    names = [None, *values]
    with ProcessPoolExecutor(a.workers) as ex:
        res = list(ex.map(flight, [a.trajectory] * len(names), [a.scenario] * len(names),
                          [values] * len(names), names, [seed] * len(names)))
    drawn, ok = res[0]
    print(f"{a.trajectory}, held-out rig {rig} (seed {seed}), tube off: RMS {drawn:.2f} cm "
          f"({'completed' if ok else 'failed'}) with every drawn value; with one back at "
          f"{a.scenario}'s:")
    rows = sorted(zip(names[1:], res[1:], strict=True), key=lambda r: r[1][0])
    for name, (rms, good) in rows:
        print(f"  {name:32s} {rms:7.2f} cm  {'completed' if good else 'failed'}  "
              f"(drawn {_toml(values[name])})")


if __name__ == "__main__":
    main()
