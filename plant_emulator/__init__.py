"""The simulated rig: physics, actuators, amplifiers, DAC, disturbances and Vicon feed."""

from plant_emulator.body import (
    CrashInfo,
)
from plant_emulator.core import (
    MocapDelivery,
    PlantCore,
    SyncDelivery,
)
from plant_emulator.faults import (
    KINDS,
    MOCAP_KINDS,
    TRIGGERS,
    ActiveFault,
    Fault,
    FaultFirer,
    FaultSchedule,
    fault_from_dict,
)
from plant_emulator.scenario import (
    DEFAULT_SCENARIOS_DIR,
    PlantScenario,
    Scenario,
    load_scenario,
    scenario_from_dict,
    write_derived,
)
from plant_emulator.truth import (
    EVENT_SCHEMA,
    EVENT_TOPIC,
    TRUTH_SCHEMA,
    TRUTH_TOPIC,
    TruthWriter,
    read_truth,
)

__all__ = [
    "DEFAULT_SCENARIOS_DIR",
    "EVENT_SCHEMA",
    "EVENT_TOPIC",
    "KINDS",
    "MOCAP_KINDS",
    "TRIGGERS",
    "TRUTH_SCHEMA",
    "TRUTH_TOPIC",
    "ActiveFault",
    "CrashInfo",
    "Fault",
    "FaultFirer",
    "FaultSchedule",
    "MocapDelivery",
    "PlantCore",
    "PlantScenario",
    "Scenario",
    "SyncDelivery",
    "TruthWriter",
    "fault_from_dict",
    "load_scenario",
    "read_truth",
    "scenario_from_dict",
    "write_derived",
]
