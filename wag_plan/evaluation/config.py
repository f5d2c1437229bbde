"""The evaluation protocol's settings, in one place.

Every default here is the published PushT planning protocol (REFERENCE.md
sections 2 and 3); the CLI maps flags onto these fields and no default lives
anywhere else.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from envs.geometry import SUCCESS_ANGLE_RAD, SUCCESS_POS_PX

PLANNER_NAMES: tuple[str, ...] = ("cem", "mppi", "icem", "shooting", "cem-policy", "icem-policy", "policy", "random",
                                  "noop")
MODEL_NAMES: tuple[str, ...] = ("wag", "cjepa", "mlp", "oracle", "oracle-latent")
# Models that plan with the true simulator (privileged baselines): the oracle scores the true
# outcome's state, the latent oracle its rendered frame's latents (evaluation.agents.true_dynamics).
SIMULATOR_MODELS: tuple[str, ...] = ("oracle", "oracle-latent")
# The models with a learned predictor (a checkpoint's file), which the lab probes and plan-elites take.
LEARNED_MODELS: tuple[str, ...] = tuple(m for m in MODEL_NAMES if m not in SIMULATOR_MODELS)
# Planners that need no world model: they are lower bounds.
MODEL_FREE_PLANNERS: tuple[str, ...] = ("random", "noop")
# Planners that read the checkpoint's proposal policy (proposal.pt, ``wag-plan train-proposal``):
# "policy" executes its proposal as it is; "cem-policy" starts CEM from it, "icem-policy" iCEM.
PROPOSAL_PLANNERS: tuple[str, ...] = ("cem-policy", "icem-policy", "policy")


@dataclass(frozen=True)
class ProtocolConfig:
    """Which episodes are evaluated and how they are run.

    episodes_per_seed: start/goal pairs drawn per seed (without replacement).
    goal_offset: env steps from start to goal inside one recorded trajectory.
    budget_steps: env steps an episode may take; success at ANY step counts.
    frameskip: env actions per model step (one 10-d action token).
    horizon: model steps per plan.
    history_len: observed frames (at frameskip spacing) given to the model.
    execute_blocks: model steps of each plan executed before replanning; None =
        the whole plan (``horizon``), as the published protocol prescribes. Fewer
        closes the loop more often (more plans per episode).
    """

    episodes_per_seed: int = 50
    goal_offset: int = 25
    budget_steps: int = 50
    frameskip: int = 5
    horizon: int = 5
    history_len: int = 3
    execute_blocks: int | None = None

    def __post_init__(self) -> None:
        for name in ("episodes_per_seed", "goal_offset", "budget_steps", "frameskip", "horizon", "history_len"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.execute_blocks is not None and not 1 <= self.execute_blocks <= self.horizon:
            raise ValueError(f"execute_blocks must be in 1..horizon ({self.horizon}) or None, "
                             f"got {self.execute_blocks}")

    @property
    def steps_per_plan(self) -> int:
        """Env steps of one plan (what an agent returns)."""
        return self.horizon * self.frameskip

    @property
    def steps_executed(self) -> int:
        """Env steps of each plan executed before the next plan."""
        blocks = self.horizon if self.execute_blocks is None else self.execute_blocks
        return blocks * self.frameskip

    @property
    def n_plans(self) -> int:
        """Plans per episode (the last one may execute fewer than ``steps_executed`` steps)."""
        return -(-self.budget_steps // self.steps_executed)

    @property
    def action_dim(self) -> int:
        """One action token: ``frameskip`` relative (x, y) actions, step-major."""
        return 2 * self.frameskip


@dataclass(frozen=True)
class PlannerConfig:
    """Sampling budget of the optimiser (CEM's names; MPPI/iCEM/shooting reuse them).

    mppi_temperature: MPPI's temperature, in cost units (``planners.MPPI``'s default 1.0).
    """

    num_samples: int = 300
    num_elites: int = 30
    iterations: int = 30
    init_std: float = 1.0
    mppi_temperature: float = 1.0

    def __post_init__(self) -> None:
        if min(self.num_samples, self.num_elites, self.iterations) < 1:
            raise ValueError(f"planner budget must be positive, got {self}")
        if self.num_elites > self.num_samples:
            raise ValueError(f"num_elites {self.num_elites} > num_samples {self.num_samples}")
        if not self.init_std > 0:
            raise ValueError(f"init_std must be > 0, got {self.init_std}")
        if not self.mppi_temperature > 0:
            raise ValueError(f"mppi_temperature must be > 0, got {self.mppi_temperature}")

    def settings_of(self, planner: str) -> dict[str, Any]:
        """The settings that ``planner`` reads, as results record them (and resume compares):
        MPPI's temperature only for MPPI, so other planners' runs keep their fingerprint; and the
        removed gradient refinement's settings at the fixed values every result recorded, so that
        results written before its removal still resume."""
        settings = dataclasses.asdict(self)
        if planner != "mppi":
            del settings["mppi_temperature"]
        return {**settings, **REMOVED_REFINEMENT_SETTINGS}

    def label(self) -> str:
        return f"{self.num_samples}/{self.num_elites}/{self.iterations}"


# What results.json's planner_config recorded for the gradient refinement (evaluation.removed)
# while it existed; written unchanged so that fingerprints, and resuming, hold.
REMOVED_REFINEMENT_SETTINGS: dict[str, Any] = {"refine_steps": 20, "refine_lr": 0.05, "refine_count": 4}


# The true simulator is ~30 us per env step in Python: 300 x 30 x 25 steps x 100
# plans would take hours, so the oracle runs with a smaller, stated budget.
ORACLE_PLANNER = PlannerConfig(num_samples=100, num_elites=10, iterations=10)

# CEM seeded by the proposal policy searches a narrower neighbourhood of it (the policy's
# validation error is ~0.6 std per z-scored action), so that the search stays where the
# world model was trained; same samples, elites and iterations as the protocol.
PROPOSAL_CEM_PLANNER = PlannerConfig(init_std=0.5)


def default_budget(model: str, planner: str) -> PlannerConfig:
    """The budget a run gets when no flag changes it: the published 300 / 30 / 30 or the oracle's
    smaller one, with CEM-from-the-policy's narrower start."""
    base = ORACLE_PLANNER if model in SIMULATOR_MODELS else PlannerConfig()
    if planner in PROPOSAL_PLANNERS:  # ("policy" runs no search: the budget goes unused)
        return dataclasses.replace(base, init_std=PROPOSAL_CEM_PLANNER.init_std)
    return base


def budget_from_flags(model: str, planner: str, samples: int | None, elites: int | None,
                      iterations: int | None, init_std: float | None, mppi_temperature: float | None = None
                      ) -> PlannerConfig | None:
    """``--samples/--elites/--iterations/--init-std/--temperature`` over :func:`default_budget`;
    None when none is given (the run then uses the default). Elites default to at most the samples."""
    given = {"num_samples": samples, "iterations": iterations, "init_std": init_std,
             "mppi_temperature": mppi_temperature}
    if elites is None and all(v is None for v in given.values()):
        return None
    base = default_budget(model, planner)
    changes = {k: v for k, v in given.items() if v is not None}
    # An explicit --elites 0 must reach PlannerConfig's check, not become the default.
    changes["num_elites"] = elites if elites is not None else min(base.num_elites,
                                                                  changes.get("num_samples", base.num_samples))
    return dataclasses.replace(base, **changes)


@dataclass(frozen=True)
class ProposalQueryConfig:
    """How a horizon-conditioned proposal policy is asked (``wag-plan train-proposal
    --horizon-conditioned``): it is told the blocks left until the goal is due (the goal offset minus
    the steps executed); once that time has passed, ``late_blocks`` (1 = "get there in one block").
    A fixed-horizon policy ignores this."""

    late_blocks: int = 1

    def __post_init__(self) -> None:
        if self.late_blocks < 1:
            raise ValueError(f"late_blocks must be >= 1, got {self.late_blocks}")


# Which predicted steps a candidate's cost is read from: "last" = the last predicted step (the
# published protocol); "min" = the best step of the plan (success counts at ANY step, and a
# replanning agent scored at a fixed horizon keeps postponing its arrival).
COST_OVER: tuple[str, ...] = ("last", "min")


COST_SPACES = ("latent", "pose")  # the protocol's latent MSE, or the learned pose cost


def _check_cost_over(value: str) -> None:
    if value not in COST_OVER:
        raise ValueError(f"cost_over must be one of {', '.join(COST_OVER)}, got {value!r}")


@dataclass(frozen=True)
class LatentCostConfig:
    """Cost of a predicted latent state against the goal's.

    cost = slot_weight * MSE(slots) + proprio_weight * MSE(z-scored proprio), at the
    last predicted step (``cost_over="last"``, the protocol) or the best predicted
    block end (``"min"``). ``slot_weights`` (one per slot, in the encoder's order:
    background, goal zone, block, agent) weighs each slot's MSE inside the slot term,
    ``sum_s w_s MSE_s / n_slots``; None weighs them alike (the protocol's plain MSE). With
    a proposal policy, ``proposal_weight`` adds that weight times the mean squared distance
    of the candidate's z-scored actions from the policy's: a trust region that keeps the
    search where the model was trained. ``within_budget`` reads only the predicted blocks
    that start inside the episode's remaining env steps (the last of them for "last"): a
    replanning agent late in its episode is then not scored on what would happen after the
    budget has run out. Whole plans of the protocol (50 steps, 2 plans of 25) always fit, so
    it changes nothing there. ``space="pose"`` replaces the latent MSE by the learned pose cost
    (``evaluation.world_model.pose_cost``: the oracle's state distance between poses read from the predicted
    step and from the goal image's latents); the weights above are then unused.
    """

    slot_weight: float = 1.0
    proprio_weight: float = 1.0
    cost_over: str = "last"
    proposal_weight: float = 0.0
    slot_weights: tuple[float, ...] | None = None  # any sequence is stored as a tuple of floats
    within_budget: bool = False
    space: str = "latent"

    def __post_init__(self) -> None:
        if self.space not in COST_SPACES:
            raise ValueError(f"unknown cost space {self.space!r}; choose one of {', '.join(COST_SPACES)}")
        if min(self.slot_weight, self.proprio_weight) < 0 or self.slot_weight + self.proprio_weight == 0:
            raise ValueError(f"cost weights must be >= 0 and not both 0, got {self}")
        if self.slot_weights is not None:
            object.__setattr__(self, "slot_weights", tuple(float(w) for w in self.slot_weights))
            if not self.slot_weights or min(self.slot_weights) < 0 or sum(self.slot_weights) == 0:
                raise ValueError(f"slot_weights must be one weight >= 0 per slot, not all 0, got {self.slot_weights}")
        _check_cost_over(self.cost_over)
        if self.proposal_weight < 0:
            raise ValueError(f"proposal_weight must be >= 0, got {self.proposal_weight}")


SLOT_WEIGHTS_HELP = ("one weight per slot inside the slot term, in the encoder's order: background, goal zone, "
                     "block, agent (default: all alike, the protocol's MSE; e.g. 0 0 1 1 scores the moving "
                     "objects only)")


@dataclass(frozen=True)
class OracleCostConfig:
    """State-distance cost of the oracle: the success metric's errors in units of its thresholds,
    after the last simulated step (``cost_over="last"``) or at the best env step (``"min"``);
    with ``within_budget``, only the env steps left in the episode's budget are simulated."""

    pos_scale_px: float = SUCCESS_POS_PX
    angle_scale_rad: float = SUCCESS_ANGLE_RAD
    cost_over: str = "last"
    within_budget: bool = False

    def __post_init__(self) -> None:
        _check_cost_over(self.cost_over)


@dataclass(frozen=True)
class RuntimeConfig:
    """How, not what: none of these changes the protocol. Thread count, device and the episodes
    planned together change float rounding, and search amplifies it (docs/PROTOCOL.md), so compare
    runs made with the same settings."""

    device: str = "cpu"
    # Candidates per predictor call. None = auto: on CPU one call per problem, its history shared
    # by its candidates (measured 2x faster than one 15,000-candidate call: the working set stays
    # in cache); on CUDA 16,384 candidates per call.
    rollout_chunk: int | None = None
    encode_chunk: int = 512  # frames per encoder call
    workers: int = 2  # processes for the oracle's simulator rollouts (this machine's 2 cores)
    # torch intra-op threads while evaluating. None = torch's own (one per core): alone on a
    # 2-core machine, 2 threads planned a seed 2.9x faster than 1, with the same episodes; with
    # another job on the cores, 2 contended threads ran the small per-problem rollouts up to 10x
    # slower, so give 1 there.
    threads: int | None = None

    def __post_init__(self) -> None:
        # threads is checked where it is applied (wag_plan.device.apply_threads).
        if self.rollout_chunk is not None and self.rollout_chunk < 1:
            raise ValueError(f"rollout_chunk must be >= 1 (or None: auto), got {self.rollout_chunk}")
        if self.encode_chunk < 1 or self.workers < 1:
            raise ValueError(f"encode_chunk and workers must be >= 1, got {self.encode_chunk} and {self.workers}")


def config_dict(*configs: Any) -> dict[str, Any]:
    """Flat JSON-able view of several configs, keyed by class name."""
    return {type(c).__name__: dataclasses.asdict(c) for c in configs}


__all__ = ["ProtocolConfig", "PlannerConfig", "ORACLE_PLANNER", "PROPOSAL_CEM_PLANNER", "PROPOSAL_PLANNERS",
           "default_budget", "budget_from_flags", "COST_OVER", "LatentCostConfig", "ProposalQueryConfig", "OracleCostConfig",
           "RuntimeConfig", "PLANNER_NAMES", "MODEL_NAMES", "SIMULATOR_MODELS", "MODEL_FREE_PLANNERS",
           "config_dict"]
