"""Evaluation of the expert, its labels and the policies in lockstep."""

from rtmpc.evaluation.ancillary import (
    AncillaryController,
    evaluate_ancillary,
    load_ancillary,
)
from rtmpc.evaluation.augment_check import (
    check,
    unexplained,
)
from rtmpc.evaluation.expert_flights import (
    evaluate_expert,
    evaluate_nmpc_in_slot,
    placeholder_policy,
)
from rtmpc.evaluation.fit_report import (
    OUTPUTS,
    FitReport,
    format_report,
)
from rtmpc.evaluation.label_check import (
    compare,
    rms_by_bin,
)
from rtmpc.evaluation.monitor import (
    AIRBORNE_M,
    expert_envelope,
    expert_excursions,
    refresh_monitor,
)
from rtmpc.evaluation.tables import (
    EVAL_SHOWN,
    format_event,
    format_metrics,
)

__all__ = [
    "AIRBORNE_M",
    "EVAL_SHOWN",
    "OUTPUTS",
    "AncillaryController",
    "FitReport",
    "check",
    "compare",
    "evaluate_ancillary",
    "evaluate_expert",
    "evaluate_nmpc_in_slot",
    "expert_envelope",
    "expert_excursions",
    "format_event",
    "format_metrics",
    "format_report",
    "load_ancillary",
    "placeholder_policy",
    "refresh_monitor",
    "rms_by_bin",
    "unexplained",
]
