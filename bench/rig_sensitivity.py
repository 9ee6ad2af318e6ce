"""Which difference between rigs a policy is sensitive to: one family parameter at a time.

For each variation of the nominal scenario's `[rig]` family (plant_emulator.rig), the shipped
policy of TRAJ flies the rig as written with that one parameter moved to each end of its
range (vectors: every element at the same end, and alternating ends), the tube monitor off,
on training emulator seeds (hil.seeds), in lockstep. It prints the RMS position error of
each against the rig as written's on the same seeds, largest change first.

    .venv/bin/python bench/rig_sensitivity.py [--trajectory figure8] [--seeds 2]
"""

from __future__ import annotations

import argparse
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from hil.evaluate import fly
from hil.seeds import check_training
from plant_emulator import load_scenario
from protocol import REPO, load_policy, load_reference

SEED = 500
"""First emulator seed (training seeds)."""
NOMINAL = REPO / "configs" / "scenarios" / "nominal.toml"


def _toml(v: float | tuple[float, ...]) -> str:
    return (f"[{', '.join(repr(float(x)) for x in v)}]" if isinstance(v, tuple)
            else repr(float(v)))


def cases() -> list[tuple[str, str, str, float | tuple[float, ...]]]:
    """(label, section, key, value) of every one-parameter change at an end of its range."""
    sc = load_scenario("nominal")
    raw = {name: getattr(getattr(sc, name.split(".")[0]), name.split(".")[1], None)
           for name in sc.family.names()}
    out: list[tuple[str, str, str, float | tuple[float, ...]]] = []
    for v in sc.family.variations:
        base = raw[v.name]
        if v.kind == "choice":
            ends: list[tuple[str, float | tuple[float, ...]]] = [
                ("min", min(v.choices)), ("max", max(v.choices))]
        else:
            b = np.atleast_1d(np.asarray(base, dtype=float))

            def at(sign: np.ndarray, b: np.ndarray = b, v=v) -> tuple[float, ...]:
                return tuple(float(x) for x in (b * (1 + sign * v.spread) if v.kind == "scale"
                                                else b + sign * v.spread))
            ends = []
            for lab, sign in (("-", -np.ones_like(b)), ("+", np.ones_like(b))):
                end = at(sign)
                ends.append((lab, end if b.size > 1 else end[0]))
            if b.size > 1:
                alt = np.array([(-1.0) ** k for k in range(b.size)])
                ends.append(("+-", at(alt)))
        for lab, value in ends:
            out.append((f"{v.name} {lab}", v.section, v.key, value))
    return out


def flight(traj: str, scenario: str, seed: int) -> float:
    ref = load_reference(REPO / "references" / f"{traj}.npz")
    pol = load_policy(REPO / "policies" / f"{traj}.npz")
    f = fly(ref, policy=pol, seed=seed, scenario=scenario, tube=False)
    return float(f.metrics.get("rms_position_cm", np.nan))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trajectory", default="figure8")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    seeds = [SEED + k for k in range(args.seeds)]
    check_training([], seeds)
    with tempfile.TemporaryDirectory() as tmp:
        files = {"as written": str(NOMINAL)}
        for k, (label, section, key, val) in enumerate(cases()):
            p = Path(tmp) / f"case{k}.toml"
            p.write_text(f'extends = "{NOMINAL}"\nname = "case{k}"\n\n[{section}]\n'
                         f"{key} = {_toml(val)}\n")
            files[label] = str(p)
        with ProcessPoolExecutor(args.workers) as ex:
            futs = {lab: [ex.submit(flight, args.trajectory, path, s) for s in seeds]
                    for lab, path in files.items()}
            rms = {lab: np.array([f.result() for f in fs]) for lab, fs in futs.items()}
    base = rms.pop("as written")
    print(f"{args.trajectory}: RMS position (cm) with one rig parameter at an end of its "
          f"range, tube off, seeds {seeds}; as written {np.mean(base):.2f} "
          f"({', '.join(f'{x:.2f}' for x in base)})")
    for lab, r in sorted(rms.items(), key=lambda kv: -np.nanmean(kv[1])):
        print(f"  {lab:38} {np.nanmean(r):6.2f}  x{np.nanmean(r) / np.mean(base):5.2f}  "
              f"({', '.join(f'{x:.2f}' for x in r)})")


if __name__ == "__main__":
    main()
