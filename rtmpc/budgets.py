"""Training budgets: what one chain spends, the library's defaults and the jobs of
`rtmpc train --all`."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from rtmpc.expert import DisturbanceSet
from rtmpc.reference import policy_names


@dataclass(frozen=True)
class Budget:
    """How much of everything one chain spends. tube_rollouts: used only when no cached tube
    exists; select_seeds: lockstep flights per candidate policy in the selection; ft_lr: the
    Adam step the DAgger fine-tuning starts from (decayed to a tenth); dagger_samples: states
    drawn around each relabelled DAgger state with its sensitivity (0: none); envelope_seeds:
    lockstep expert flights whose excursions widen the monitor's tube (rtmpc.export);
    dagger_rollouts: rollouts (DAgger demonstrations) relabelled per DAgger iteration;
    tube_mapping_error: per-module lift calibration error the tube's W covers (fraction, 0:
    none; the rollouts fly the corners of the box, at least 16 of them: rtmpc.expert.tube_settings);
    tube_wraps: probability per completed flip of a tether wrap in the tube's W (0: none;
    rtmpc.expert.DisturbanceSet, at least 16 rollouts);
    dagger_gate: expert-gated DAgger rollouts (rtmpc.gated), the NMPC taking over outside that
    scale of the policy's tube (0: the policy flies the whole rollout, the paper's DAgger);
    canonical_q: 1 gives the network's quaternion hemisphere from rtmpc.hemisphere (w >= 0 away
    from upside down) instead of the expert's continuous path (0); wide_scale: with > 1, half
    of each step's augmentation samples are drawn in the tube that many times as wide
    (rtmpc.augment); exact_samples: with > 0, the augmented draws are replaced by that many
    NMPC-labelled draws per step (rtmpc.exact_labels), half of them in the box exact_scale x
    the tube (their solves count as spent); dagger_align: 1 relabels the DAgger states with
    the yaw the network sees (rtmpc.dagger.DaggerConfig.align); body_inputs: 1 trains a network
    without the frame alignment, seeing the body's attitude and yaw as the NMPC does
    (protocol.artifacts meta.aligned false; not with dagger_align or exact_samples);
    rigs: with > 0, the DAgger rollouts, the selection flights and the expert-envelope flights
    fly that many training rigs of the scenario's family in turn (hil.seeds.TRAINING_RIGS)
    instead of the rig as written; tube_family: with > 0, the Monte-Carlo tube's rollouts fly
    that many training rigs of the rig family (rtmpc.expert.family; two rollouts per rig at
    least), so the tube, the sampling box and the monitor hold the family's robots. Both
    draw from the family of the scenario trained for: nominal's, or an identified rig's own
    (`rtmpc train --rig`, its fitted uncertainty); residual: 1 trains a network residual to
    the expert's nominal (p - p_mpc, v - v_mpc in, u_mpc + output out: rtmpc.bc,
    protocol.artifacts meta.residual), so it learns the feedback about the nominal rather
    than the nominal command as a function of time; anchored: 1 trains it residual to the
    expert's tangential predictor u_mpc + K (z - x_mpc) instead (meta.anchored; implies
    residual; not with canonical_q or body_inputs, whose state inputs K does not take), so it
    learns only what the expert does beyond the law its augmented labels follow;
    envelope_rigs: with > 0, that many more expert-envelope flights, flight k on training rig
    k of the family (emulator seeds from rtmpc.chain.ENVELOPE_RIG_SEED), so the monitor's
    tube holds what the expert itself does on the family's robots (rtmpc.export);
    dagger_snags: with > 0, the DAgger rollouts fly the scenario with tether snags at that
    rate (1/s, the scenario's force and duration; nominal's rate is 0.02/s), so the states
    the network reaches after a catch of the wire are relabelled by the expert
    (rtmpc.chain.snag_scenario); tube_snags: with > 0, the Monte-Carlo tube's W also holds
    tether snags at that rate (1/s; rtmpc.expert.DisturbanceSet, at least 16 rollouts), so the
    tube, the sampling box and the monitor hold the excursions a catch of the wire makes.
    """

    name: str
    tube_rollouts: int
    samples_per_step: int
    bc_epochs: int
    bc_patience: int
    bc_max_seconds: float | None
    dagger_iterations: int
    ft_epochs: int
    ft_patience: int
    select_seeds: int
    batch: int = 1024
    ft_lr: float = 1e-3
    dagger_samples: int = 0
    envelope_seeds: int = 3
    dagger_rollouts: int = 1
    tube_mapping_error: float = 0.0
    tube_wraps: float = 0.0
    dagger_gate: float = 0.0
    canonical_q: int = 0
    phase_time: int = 0
    ft_keep_initial: int = 0
    wide_scale: float = 1.0
    exact_samples: int = 0
    exact_scale: float = 1.0
    dagger_align: int = 0
    body_inputs: int = 0
    rigs: int = 0
    tube_family: int = 0
    residual: int = 0
    anchored: int = 0
    envelope_rigs: int = 0
    dagger_snags: float = 0.0
    tube_snags: float = 0.0


BUDGETS = {
    # the paper's ranges at the low end, sized for `rtmpc train saccade` <= 15 min on 2 cores
    "full": Budget("full", tube_rollouts=16, samples_per_step=100, bc_epochs=250,
                   bc_patience=30, bc_max_seconds=None, dagger_iterations=5, ft_epochs=60,
                   ft_patience=15, select_seeds=2),
    # the library beyond the saccade on 2 cores in hours, not days: the tube that
    # `rtmpc expert-report` cached (3 rollouts), two DAgger iterations, BC for up to 8x the
    # full budget's gradient steps, capped at 15 min (measured: with the saccade's steps the
    # repeated saccade's BC ended at 2.4x the saccade's validation loss and flew at 5 cm RMS;
    # with 2.4x the steps the x-shape's BC still missed the labels u_mpc + K dx it was trained
    # on by 0.35 m g of thrust where its flight strayed 2.4 cm, and was still improving;
    # a patience of 200 epochs: while the step is still large the validation loss jitters by
    # +-20 %, and a patience of 60 stopped the plus-shape's BC after 243 epochs at 7 cm RMS);
    # a fine-tuning step a fifth of the full budget's (measured on the flip: at 1e-3 the
    # first fine-tuning on one rollout's 775 rows made the policy crash in the next rollout)
    "library": Budget("library", tube_rollouts=3, samples_per_step=100, bc_epochs=2000,
                      bc_patience=200, bc_max_seconds=900.0, dagger_iterations=2, ft_epochs=60,
                      ft_patience=15, select_seeds=2, ft_lr=2e-4, dagger_samples=20),
    # a smoke test of the whole chain (tests, CI): tiny everything
    "quick": Budget("quick", tube_rollouts=2, samples_per_step=10, bc_epochs=15,
                    bc_patience=5, bc_max_seconds=20.0, dagger_iterations=1, ft_epochs=5,
                    ft_patience=3, select_seeds=1, batch=256, envelope_seeds=0),
}


SWEEP_BC_EPOCHS = 2000
"""BC epochs of the size sweep: at the full budget's 250 the 8-neuron saccade policy's BC
was still improving (validation 0.11 at epoch 248) and flew at 6.8 cm with tube exits; with up
to 2000 it stopped early at 672 epochs (validation 0.06, 99 s) and flew at 0.87 cm."""
SHIPPED_SEEDS: dict[tuple[str, int], int] = {
    # the 16-neuron saccade: seed 0's chain ends at 1.12x the expert over the five lockstep
    # seeds (and three more tries with other budgets at 1.12-1.21x), seed 1's at 1.00x
    # (docs/imitation.md, "The 16-neuron saccade")
    ("saccade", 16): 1,
}
"""Training seed of `rtmpc train --all` per (trajectory, hidden); the rest train with 0."""


def jobs(args: argparse.Namespace) -> list[tuple[str, int, Budget, int]]:
    """(trajectory, hidden, Budget, seed) to train, in order, without repeats; the named
    trajectories with the command line's budget and seed, --all's with the shipped ones."""

    out = [(t, args.hidden, budget_of(args, t), args.seed) for t in args.traj]
    if args.all:
        sweep = overridden(BUDGETS["full"], {"bc_epochs": SWEEP_BC_EPOCHS})
        out += [(t, 128, library_budget(t), SHIPPED_SEEDS.get((t, 128), 0))
                for t in policy_names()]
        out += [("saccade", h, sweep, SHIPPED_SEEDS.get(("saccade", h), 0))
                for h in (8, 16, 32, 64)]
    first: dict[tuple[str, int], tuple[Budget, int]] = {}
    for name, hidden, budget, seed in out:
        first.setdefault((name, hidden), (budget, seed))
    return [(name, hidden, budget, seed) for (name, hidden), (budget, seed) in first.items()]


OVERRIDES = (("bc_epochs", "e", 1, 1), ("dagger_rollouts", "r", 1, 1),
             ("dagger_iterations", "i", 0, 1), ("tube_mapping_error", "m", 0.0, 100),
             ("dagger_gate", "g", 0.0, 100), ("ft_epochs", "f", 1, 1),
             ("ft_lr", "l", 1e-5, 1e5), ("bc_minutes", "t", 1, 1),
             ("select_seeds", "s", 1, 1), ("dagger_samples", "d", 0, 1),
             ("canonical_q", "c", 0, 1), ("phase_time", "p", 0, 1),
             ("ft_keep_initial", "k", 0, 1), ("wide_scale", "w", 1.0, 10),
             ("exact_samples", "x", 0, 1), ("exact_scale", "z", 1.0, 10),
             ("dagger_align", "a", 0, 1), ("body_inputs", "b", 0, 1),
             ("tube_wraps", "o", 0.0, 100), ("rigs", "y", 0, 1),
             ("tube_family", "q", 0, 1), ("residual", "u", 0, 1), ("anchored", "n", 0, 1),
             ("envelope_rigs", "v", 0, 1), ("dagger_snags", "j", 0.0, 10),
             ("tube_snags", "h", 0.0, 10))
"""(Budget field = option --FIELD, tag in the budget's name, smallest value, factor of the
value in the tag: `m33` is a 0.33 mapping error, `l20` a fine-tuning step of 2e-4, in steps of
1e-5, `w20` a sampling box twice the tube, `o40` a tube whose W wraps the tether after 40 % of
the flips, `z20` NMPC-labelled draws in one, `q8` a tube over eight training rigs, `u1` a
residual network, `v32` the expert's envelope over 32 training rigs, `j10` DAgger rollouts
with a tether snag per second on average, `h10` a tube whose W holds a tether snag per
second; `bc_minutes` sets the
budget's bc_max_seconds)."""
SHIPPED_OVERRIDES: dict[str, dict[str, float]] = {
    # the saccade: a tether snag at its reversal (2.25 s) made the full budget's network fail
    # on 3 of 4 training rigs with the monitor off, where the expert stays inside its tube;
    # one snag at every 0.1 s on training rigs 0-3 (bench/snag_sweep.py, 196 flights), judged
    # by one monitor: the full budget retrained 2 not completed, 3 handovers, 578 ms longest
    # outside; with 20 sensitivity draws around each DAgger relabel (the library budget's) 0,
    # 1, 124 ms; with DAgger rollouts meeting two snags a second as well 0, 1, 77 ms
    # (docs/results/findings.md, "The saccade's reversal snag")
    "saccade": {"dagger_samples": 20, "dagger_snags": 2.0},
    # two DAgger iterations left the plus-shape leaving its tube at the 6.2 s turn in every
    # flight (1.64x the expert); four bring it to 1.03x, 5/5 (docs/imitation.md); a residual
    # network (rtmpc.bc) with expert-gated rollouts and fine-tuning up to 200 epochs: on
    # training rigs 0-7 with the monitor off none would leave its tube (the whole-command
    # network: 2 of 8; bench/tube_budget.py), where the residual one with the paper's
    # ungated DAgger crashed its first rollouts and failed selection (findings.md)
    # anchored to the tangential predictor with the family monitor (the recipe of the figure 8
    # and of a new trajectory, chosen before it was flown): 80 of 80 held-out rigs 1000-1019,
    # 1140-1199 at 0.66-0.71 cm mean, where the residual network flew 76 of 80 at 0.67-0.74
    # (findings.md, "The plus-shape anchored")
    "plus_shape": {"dagger_iterations": 4, "residual": 1, "dagger_gate": 1.0,
                   "ft_epochs": 200, "anchored": 1},
    # the x-shape likewise: DAgger 1 of two left its tube in 3 of 5 lockstep flights (12.8x);
    # with the tilt-only sampling DAgger 3 of four flies 5 of 5 inside it, 1.03x the expert,
    # where DAgger 2 and 4 leave it (docs/imitation.md); residual: on training rigs 0-7 none
    # would leave its tube (the whole-command network: 1 of 8; gated: 1 of 8)
    "x_shape": {"dagger_iterations": 4, "residual": 1},
    # the repeated saccade is the policy the robustness experiments fly: its tube's W also
    # holds per-module calibration errors up to +-15 % (three times the nominal rig's), whose
    # wrench biases contain the mapping_error_33 scenario's (+33/-33/+20/-10 % gives the thrust
    # and torque bias of a +-11.5 % split); with the [tube] W alone every lockstep flight on
    # that rig left the tube in theta_y, with this one none does (docs/results/findings.md)
    "repeated_saccade": {"tube_mapping_error": 0.15},
    # the figure 8: with the policy flying every DAgger rollout alone they strayed 8-36 cm
    # and no candidate stayed in its tube (20.7x the expert); expert-gated rollouts
    # (rtmpc.gated) and fine-tuning up to 200 epochs per iteration (the 60 of the budget ended
    # every iteration still improving) give DAgger 4 at 1.02x, 5/5 (docs/imitation.md);
    # residual (rtmpc.bc): its BC fits the labels 5-10x closer, and on training rigs 0-7 with
    # the monitor off none of its flights would leave the tube (the whole-command network: 5
    # of 8) at 0.66-1.92 cm, the expert's 0.66-1.96 (docs/results/findings.md); anchored to the
    # tangential predictor, it fails only where its expert leaves the tube, and with the
    # monitor over the family (make policies) flew 59 of 60 held-out rigs 1080-1139 (the
    # residual network 45 of 60; findings.md, "The monitor's tube over the family's rigs")
    "figure8": {"dagger_iterations": 4, "dagger_gate": 1.0, "ft_epochs": 200, "residual": 1,
                "anchored": 1},
    # the hover likewise (its 34 s BC is time-capped: 245 epochs in 15 min): DAgger 1-2 left
    # the tube in selection (9.7-10 cm), DAgger 3-4 fly 5/5 at 1.00x; the gate fired on 1-2 %
    # of the rollouts' ticks only (docs/imitation.md)
    "hover": {"dagger_iterations": 4, "dagger_gate": 1.0, "ft_epochs": 200},
    # the ten flips: one block (hover, flip, hover) flown ten times; with the canonical
    # quaternion sign and the phase map every flip has the first one's network inputs, BC
    # fits the flips 15-20x closer and flies all ten in 3 of 5 lockstep flights (none
    # before); the DAgger candidates (gated rollouts) all leave the tube in selection, so the
    # BC policy was selected (docs/imitation.md, "The ten flips: one block learnt once");
    # relabelled at the yaw the network sees (the NMPC regulates yaw, the network cannot see
    # it) DAgger improves it to 9 of 10 lockstep flights ("DAgger relabels at the yaw the
    # network sees"), and fails where the NMPC fed the same yaw-free state fails; a network
    # that sees the yaw (no frame alignment) learns the NMPC's yaw hold: DAgger 3 selected,
    # 10 of 10 on seeds 0-9, 25 of 30 on seeds 0-29 against the aligned policy's 21
    # ("The ten flips: a network that sees the yaw"); the shipped artifact's monitor then
    # holds the expert's envelope over 16 more emulator flights (`rtmpc refresh-monitor
    # policies/flips_10.npz --expert-seeds 16 --expert-first-seed 100
    # --add`, which `make policies` runs after training): in tether wraps the expert itself
    # left the three-flight bound
    # (docs/results/findings.md, "Ten flips")
    "flips_10": {"bc_epochs": 6000, "bc_minutes": 25, "canonical_q": 1, "phase_time": 1,
                 "dagger_iterations": 4, "dagger_gate": 1.0, "ft_epochs": 200,
                 "body_inputs": 1},
}
"""Budget overrides of `rtmpc train --all` per library trajectory (fields of OVERRIDES)."""

NEW_TRAJECTORY: dict[str, float] = {"anchored": 1, "envelope_rigs": 32}
"""What a trajectory outside the library trains with on top of the full budget, by default
and with `--budget shipped` (`--anchored 0`, `--envelope-rigs 0` leave them out): the
network anchored to the expert's tangential predictor, and a monitor whose tube holds the
expert's own excursions on 32 training rigs of the family. The new trajectory quick_steps
(examples/trajectories/) with the full budget flew 5 of 20 held-out rigs 1040-1059 as a
whole-command network, 18 of 20 anchored, and on rigs 1060-1079, flown after this choice, 9
and 19 of 20; every failure left a tube the expert itself leaves on such rigs. With the
envelope over 32 training rigs added (chosen before any flight of it), rigs 1080-1139 flew
60 of 60, anchored alone 56 of 60 (docs/results/findings.md, "A network anchored to the
tangential predictor", "The monitor's tube over the family's rigs")."""


def library_budget(name: str) -> Budget:
    """The budget `make policies` trains library trajectory `name` with: the full budget for
    the saccade, the library budget for the rest, with SHIPPED_OVERRIDES, named as the
    command line would name them (e.g. `library+i4`)."""

    return overridden(BUDGETS["full" if name == "saccade" else "library"],
                      SHIPPED_OVERRIDES.get(name, {}))


def overridden(b: Budget, over: dict[str, float]) -> Budget:
    """Budget b with the OVERRIDES fields in `over` replaced, named after them (e.g.
    `library+i4`, `library+m33`); b itself when `over` is empty."""
    if not over:
        return b
    tags = [f"{tag}{round(over[field] * scale)}" for field, tag, _, scale in OVERRIDES
            if field in over]
    fields: dict[str, Any] = dict(over)  # int and float fields alike
    if "bc_minutes" in fields:  # the option in minutes, the budget's field in seconds
        fields["bc_max_seconds"] = 60.0 * fields.pop("bc_minutes")
    return replace(b, **fields, name="+".join([b.name, *tags]))


def budget_of(args: argparse.Namespace, traj: str | None = None) -> Budget:
    """The named budget with the command line's overrides; an overridden budget is
    named e.g. `full+e2000` or `library+r3` (BC epochs, DAgger rollouts) so its
    artifacts say so. `--budget shipped`: the recipe `make policies` trains library
    trajectory `traj` with (library_budget; the full budget for a trajectory outside the
    library), the overrides on top of it. A trajectory outside the library (a reference
    .npz not named like a library one) gets NEW_TRAJECTORY on top of the full budget."""

    over = {}
    for field, _, lowest, _ in OVERRIDES:
        value = getattr(args, field)
        if value is None:
            continue
        if value < lowest:
            raise SystemExit(f"rtmpc train: --{field.replace('_', '-')} must be >= {lowest}")
        over[field] = value
    for field, w_field in (("tube_mapping_error", "mapping_error"),
                           ("tube_wraps", "wrap_probability"), ("tube_snags", "snag_rate")):
        if field in over:  # the tube's W checks its own bounds
            try:
                DisturbanceSet(**{w_field: over[field]})
            except ValueError as e:
                option = field.replace("_", "-")
                raise SystemExit(f"rtmpc train: --{option}: {e}") from None
    name = Path(traj).stem if traj is not None and traj.endswith(".npz") else traj
    library = name is not None and name in policy_names()
    if args.budget == "shipped":
        b = BUDGETS["library" if library and name != "saccade" else "full"]
        over = {**(SHIPPED_OVERRIDES.get(str(name), {}) if library else NEW_TRAJECTORY),
                **over}
    else:
        b = BUDGETS[args.budget]
        if args.budget == "full" and traj is not None and not library:
            over = {**NEW_TRAJECTORY, **over}
    for key in ("anchored", "envelope_rigs"):  # `--KEY 0` on a budget without it: the budget
        if over.get(key) == 0 and not getattr(b, key):
            over.pop(key)
    if over.get("tube_family", b.tube_family) and over.get("tube_mapping_error",
                                                            b.tube_mapping_error):
        raise SystemExit("rtmpc train: --tube-family draws each rig's own calibration errors: "
                         "give it or --tube-mapping-error, not both")
    return overridden(b, over)
