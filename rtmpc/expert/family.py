"""The rig family as the Monte-Carlo tube's model plant sees it.

A scenario's `[rig]` table (plant_emulator.rig) varies the physical robot: its mass, inertia,
arms and per-module calibration are what change the wrench the model plant feels for a
command. The tube's rollouts fly training rigs of that family (hil.seeds.TRAINING_RIGS) with
those values, so the tube, the sampling box around it and the monitor built on it contain
the robots the policy will meet, not only the one as written. Actuator bandwidth and delay,
the mocap's rate, latency and noise are left out here: the model plant has no actuator or
sensing (rtmpc.artifact's LAG and estimation margin stand for them).

An identified rig (`rtmpc identify`'s scenario file, `rtmpc train --rig`) is a RigModel of
the file as written (`scenario_rig`), and its `[rig]` table, the fit's uncertainty, is the
family its training rigs are drawn from (`rig_model(index, file)`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

from hil.seeds import TRAINING_RIGS, check_training
from plant_emulator import load_scenario
from robot_model import RobotParams


@dataclass(frozen=True)
class RigModel:
    """One rig in the model plant's terms: mass, inertia and arm scales (dimensionless,
    against configs/robot.toml) and the per-module lift calibration errors e_i (4,), each
    module delivering (1 + e_i) of its share. rig_seed: the family member, None for a
    scenario's rig as written."""

    rig_seed: int | None
    mass_scale: float
    inertia_scale: float
    arm_scale: float
    lift_error: tuple[float, float, float, float]

    def params(self, nominal: RobotParams) -> RobotParams:
        """The model plant's parameters of this rig, from configs/robot.toml's `nominal`."""
        return nominal.perturbed(self.mass_scale, self.inertia_scale, self.arm_scale)


def scenario_rig(scenario: str, rig_seed: int | None = None) -> RigModel:
    """The rig of a scenario (name or path) in the model plant's terms: as written
    (rig_seed None) or that member of its `[rig]` family."""
    s = load_scenario(scenario, rig_seed=rig_seed)
    e = s.actuator.mapping_error
    return RigModel(rig_seed=rig_seed, mass_scale=s.plant.mass_scale,
                    inertia_scale=s.plant.inertia_scale, arm_scale=s.plant.arm_scale,
                    lift_error=(float(e[0]), float(e[1]), float(e[2]), float(e[3])))


def rig_model(index: int, scenario: str = "nominal") -> RigModel:
    """Training rig `index` of the scenario's family (TRAINING_RIGS[index]), checked to be a
    training rig (hil.seeds)."""
    if not 0 <= index < len(TRAINING_RIGS):
        raise ValueError(f"rig index {index} outside the {len(TRAINING_RIGS)} training rigs")
    seed = TRAINING_RIGS[index]
    check_training([seed], [])
    return scenario_rig(scenario, seed)


@dataclass(frozen=True)
class RigFile:
    """The scenario file of the rig a training is for (`rtmpc train --rig`). path: absolute,
    as the lockstep flights and the tube take it; digest: sha256 of the file's bytes (12 hex
    digits), in the run folders' hashes and the policy's provenance; model: the rig as
    written."""

    path: str
    digest: str
    model: RigModel

    def provenance(self, nominal: RobotParams) -> dict[str, object]:
        """What a policy artifact records of it: file, digest, the expert model's mass (kg)
        and inertia (kg m^2) from configs/robot.toml's `nominal`, the lift errors."""
        p = self.model.params(nominal)
        return {"file": self.path, "sha256": self.digest, "mass_kg": p.mass,
                "inertia_kg_m2": list(p.inertia), "arm_m": [p.arm_x, p.arm_y],
                "lift_error": list(self.model.lift_error)}


def load_rig_file(path: str | Path) -> RigFile:
    """An identified rig's scenario file, validated as the emulator loads it (ConfigError,
    OSError)."""
    p = Path(path).resolve()
    digest = hashlib.sha256(p.read_bytes()).hexdigest()[:12]
    return RigFile(path=str(p), digest=digest, model=scenario_rig(str(p)))
