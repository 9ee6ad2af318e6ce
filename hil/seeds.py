"""Which rigs and seeds train and which judge: the held-out separation, in one place.

A flight is fixed by (scenario, rig seed, emulator seed). The rig seed draws a member of the
scenario's rig family (plant_emulator.rig) and None is the rig as written. The emulator seed
drives that rig's disturbances and sensor noise.

Training, DAgger rollouts, the Monte-Carlo tube, policy selection and monitor calibration fly
the rig as written or rigs from TRAINING_RIGS, with emulator seeds from TRAINING_SEEDS.
Held-out evaluation flies rigs from HELDOUT_RIGS only, with emulator seeds from
HELDOUT_SEEDS only. The two sets of each kind are disjoint, and every held-out entry point
calls `check_heldout`, so no evaluation path can reach a rig or a seed that training saw.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

TRAINING_RIGS = range(0, 1000)
"""Rig seeds the offline pipeline may draw (DAgger, tube, selection, monitor)."""
HELDOUT_RIGS = range(1000, 2000)
"""Rig seeds that only the held-out evaluation flies."""
TRAINING_SEEDS = range(0, 100_000)
"""Emulator seeds of training flights: every seed the pipeline uses today is below 10 000."""
HELDOUT_SEEDS = range(100_000, 200_000)
"""Emulator seeds of held-out flights."""


class SeedLeak(ValueError):
    """A training path asked for a held-out rig or seed, or the other way round."""


@dataclass(frozen=True)
class HeldoutFlight:
    """One held-out flight: rig seed and emulator seed."""

    rig_seed: int
    seed: int


def check_heldout(rig_seed: int | None, seed: int) -> None:
    """Raise SeedLeak unless (rig_seed, seed) is a held-out pair."""
    if rig_seed is None or rig_seed not in HELDOUT_RIGS:
        raise SeedLeak(f"rig seed {rig_seed!r} is not held out: held-out evaluation flies "
                       f"rigs {HELDOUT_RIGS.start}-{HELDOUT_RIGS.stop - 1} only (the rig as "
                       "written and lower rig seeds are training rigs)")
    if seed not in HELDOUT_SEEDS:
        raise SeedLeak(f"emulator seed {seed} is not held out: held-out evaluation flies "
                       f"seeds {HELDOUT_SEEDS.start}-{HELDOUT_SEEDS.stop - 1} only")


def check_training(rig_seeds: Iterable[int | None], seeds: Iterable[int]) -> None:
    """Raise SeedLeak if a training path would fly a held-out rig or emulator seed."""
    for r in rig_seeds:
        if r is not None and r not in TRAINING_RIGS:
            raise SeedLeak(f"rig seed {r} is not a training rig "
                           f"({TRAINING_RIGS.start}-{TRAINING_RIGS.stop - 1})")
    for s in seeds:
        if s not in TRAINING_SEEDS:
            raise SeedLeak(f"emulator seed {s} is not a training seed "
                           f"({TRAINING_SEEDS.start}-{TRAINING_SEEDS.stop - 1})")


def heldout_flights(rigs: int, first: int = 0) -> list[HeldoutFlight]:
    """`rigs` held-out flights, one per rig, from the `first`-th held-out rig on.

    Rig k flies emulator seed HELDOUT_SEEDS[k], so every rig has its own disturbances.
    """
    if rigs < 0 or first < 0 or first + rigs > len(HELDOUT_RIGS):
        raise ValueError(f"held-out rigs {first}..{first + rigs - 1} outside the "
                         f"{len(HELDOUT_RIGS)} held-out rigs")
    out = [HeldoutFlight(HELDOUT_RIGS[first + k], HELDOUT_SEEDS[first + k])
           for k in range(rigs)]
    for f in out:
        check_heldout(f.rig_seed, f.seed)
    return out
