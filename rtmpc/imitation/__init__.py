"""Imitation learning: sampling augmentation, behaviour cloning, DAgger."""

from rtmpc.imitation.augment import (
    AugmentConfig,
    Dataset,
    body_x_axes,
    demo_dataset,
    draw_states,
    nn_inputs,
    outputs_to_nn,
    project_polytope,
    sample_tube_states,
    yaw_free,
)
from rtmpc.imitation.bc import (
    IN_STD_FLOOR,
    OUT_STD_FLOOR,
    BcConfig,
    FitResult,
    Normalization,
    Weights,
    fit,
    make_mlp,
    split_steps,
)
from rtmpc.imitation.dagger import (
    DaggerConfig,
    DaggerResult,
    DaggerStep,
    Relabelled,
    relabel,
)
from rtmpc.imitation.exact_labels import (
    CHUNK_STEPS,
    ExactConfig,
    ExactResult,
    ExactTask,
    exact_dataset,
    label_chunk,
    labelled_steps,
)
from rtmpc.imitation.gated import (
    Gate,
    GatedController,
)
from rtmpc.imitation.hemisphere import (
    canonical_hemispheres,
    canonical_nominal,
)
from rtmpc.imitation.periodic import (
    find_phase_map,
    phased,
)

__all__ = [
    "CHUNK_STEPS",
    "IN_STD_FLOOR",
    "OUT_STD_FLOOR",
    "AugmentConfig",
    "BcConfig",
    "DaggerConfig",
    "DaggerResult",
    "DaggerStep",
    "Dataset",
    "ExactConfig",
    "ExactResult",
    "ExactTask",
    "FitResult",
    "Gate",
    "GatedController",
    "Normalization",
    "Relabelled",
    "Weights",
    "body_x_axes",
    "canonical_hemispheres",
    "canonical_nominal",
    "demo_dataset",
    "draw_states",
    "exact_dataset",
    "find_phase_map",
    "fit",
    "label_chunk",
    "labelled_steps",
    "make_mlp",
    "nn_inputs",
    "outputs_to_nn",
    "phased",
    "project_polytope",
    "relabel",
    "sample_tube_states",
    "split_steps",
    "yaw_free",
]
