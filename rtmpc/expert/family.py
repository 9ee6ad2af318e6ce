"""The rig family as the Monte-Carlo tube's model plant sees it.

A scenario's `[rig]` table (plant_emulator.rig) varies the physical robot: its mass, inertia,
arms and per-module calibration are what change the wrench the model plant feels for a
command. The tube's rollouts fly training rigs of that family (hil.seeds.TRAINING_RIGS) with
those values, so the tube, the sampling box around it and the monitor built on it contain
the robots the policy will meet, not only the one as written. Actuator bandwidth and delay,
the mocap's rate, latency and noise are left out here: the model plant has no actuator or
sensing (rtmpc.artifact's LAG and estimation margin stand for them).
"""

from __future__ import annotations

from dataclasses import dataclass

from hil.seeds import TRAINING_RIGS, check_training
from plant_emulator import load_scenario
from robot_model import RobotParams


@dataclass(frozen=True)
class RigModel:
    """One training rig in the model plant's terms: mass, inertia and arm scales
    (dimensionless) and the per-module lift calibration errors e_i (4,), each module
    delivering (1 + e_i) of its share."""

    rig_seed: int
    mass_scale: float
    inertia_scale: float
    arm_scale: float
    lift_error: tuple[float, float, float, float]

    def params(self, nominal: RobotParams) -> RobotParams:
        """The model plant's parameters of this rig, from the expert's `nominal`."""
        return nominal.perturbed(self.mass_scale, self.inertia_scale, self.arm_scale)


def rig_model(index: int, scenario: str = "nominal") -> RigModel:
    """Training rig `index` of the scenario's family (TRAINING_RIGS[index]), checked to be a
    training rig (hil.seeds)."""
    if not 0 <= index < len(TRAINING_RIGS):
        raise ValueError(f"rig index {index} outside the {len(TRAINING_RIGS)} training rigs")
    seed = TRAINING_RIGS[index]
    check_training([seed], [])
    s = load_scenario(scenario, rig_seed=seed)
    e = s.actuator.mapping_error
    return RigModel(rig_seed=seed, mass_scale=s.plant.mass_scale,
                    inertia_scale=s.plant.inertia_scale, arm_scale=s.plant.arm_scale,
                    lift_error=(float(e[0]), float(e[1]), float(e[2]), float(e[3])))
