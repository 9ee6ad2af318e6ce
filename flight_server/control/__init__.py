"""Who commands the wrench and how it reaches the DAC: the policy runtime
with frame alignment (NumPy, or the exported C through ctypes), the tube
monitor, the geometric fallback, the reference tracks, and the allocation to
four amplitudes."""

from flight_server.control.alignment import (
    DEGENERATE_SIN,
    Aligner,
    align,
    same_hemisphere,
    torque_to_body,
    yaw_correction,
    yaw_cs,
)
from flight_server.control.amplitudes import (
    AmplitudeAllocator,
)
from flight_server.control.anchor import (
    END_MARGIN_S,
    AnchorConfig,
    TakeoffAnchor,
)
from flight_server.control.compensation import (
    ForceCompensation,
)
from flight_server.control.compiled import (
    CompiledAllocator,
    CompiledGeometricController,
    CompiledPolicyRuntime,
    CompiledReferenceTrack,
    CompiledTubeMonitor,
)
from flight_server.control.controller import (
    DEFAULT_CONTROLLER_TOML,
    ControllerFileConfig,
    GeometricConfig,
    GeometricController,
    RateDivider,
    StateLike,
    load_controller_config,
    project_to_polytope,
)
from flight_server.control.cpolicy import (
    C_POLICY_VARIANTS,
    CPolicy,
    CPolicyConfig,
    PolicySlot,
    artifact_digest,
    library_identity,
)
from flight_server.control.floor_tilt import (
    FloorTiltConfig,
    FloorTiltLimit,
)
from flight_server.control.monitor import (
    COMPONENTS,
    TubeConfig,
    TubeMonitor,
    TubeStatus,
    tube_coordinates,
)
from flight_server.control.policy import (
    PolicyRuntime,
)
from flight_server.control.reference import (
    ReferenceConfig,
    ReferenceTrack,
    hover_reference,
    landing_reference,
    takeoff_reference,
)
from flight_server.control.thrust_gain import (
    ThrustGain,
)

__all__ = [
    "COMPONENTS",
    "C_POLICY_VARIANTS",
    "DEFAULT_CONTROLLER_TOML",
    "DEGENERATE_SIN",
    "END_MARGIN_S",
    "Aligner",
    "AmplitudeAllocator",
    "AnchorConfig",
    "CPolicy",
    "CPolicyConfig",
    "CompiledAllocator",
    "CompiledGeometricController",
    "CompiledPolicyRuntime",
    "CompiledReferenceTrack",
    "CompiledTubeMonitor",
    "ControllerFileConfig",
    "FloorTiltConfig",
    "FloorTiltLimit",
    "ForceCompensation",
    "GeometricConfig",
    "GeometricController",
    "PolicyRuntime",
    "PolicySlot",
    "RateDivider",
    "ReferenceConfig",
    "ReferenceTrack",
    "StateLike",
    "TakeoffAnchor",
    "ThrustGain",
    "TubeConfig",
    "TubeMonitor",
    "TubeStatus",
    "align",
    "artifact_digest",
    "hover_reference",
    "landing_reference",
    "library_identity",
    "load_controller_config",
    "project_to_polytope",
    "same_hemisphere",
    "takeoff_reference",
    "torque_to_body",
    "tube_coordinates",
    "yaw_correction",
    "yaw_cs",
]
