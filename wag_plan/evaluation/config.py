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

PLANNER_NAMES: tuple[str, ...] = ("cem", "mppi", "icem", "shooting", "cem-policy", "policy", "random", "noop")
MODEL_NAMES: tuple[str, ...] = ("wag", "cjepa", "oracle")
# Planners that need no world model: they are lower bounds.
MODEL_FREE_PLANNERS: tuple[str, ...] = ("random", "noop")
# Planners that read the checkpoint's proposal policy (proposal.pt, ``wag-plan train-proposal``):
# "policy" executes its proposal as it is; "cem-policy" starts CEM from it.
PROPOSAL_PLANNERS: tuple[str, ...] = ("cem-policy", "policy")


@dataclass(frozen=True)
class ProtocolConfig:
    """Which episodes are evaluated and how they are run.

    episodes_per_seed: start/goal pairs drawn per seed (without replacement).
    goal_offset: env steps from start to goal inside one recorded trajectory.
    budget_steps: env steps an episode may take; success at ANY step counts.
    frameskip: env actions per model step (one 10-d action token).
    horizon: model steps per plan; horizon * frameskip env steps are executed
        before replanning (the whole plan, as the protocol prescribes).
    history_len: observed frames (at frameskip spacing) given to the model.
    """

    episodes_per_seed: int = 50
    goal_offset: int = 25
    budget_steps: int = 50
    frameskip: int = 5
    horizon: int = 5
    history_len: int = 3

    def __post_init__(self) -> None:
        for name in ("episodes_per_seed", "goal_offset", "budget_steps", "frameskip", "horizon", "history_len"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")

    @property
    def steps_per_plan(self) -> int:
        return self.horizon * self.frameskip

    @property
    def n_plans(self) -> int:
        """Plans per episode (the last one may execute fewer than ``steps_per_plan`` steps)."""
        return -(-self.budget_steps // self.steps_per_plan)

    @property
    def action_dim(self) -> int:
        """One action token: ``frameskip`` relative (x, y) actions, step-major."""
        return 2 * self.frameskip


@dataclass(frozen=True)
class PlannerConfig:
    """Sampling budget of the optimiser (CEM's names; MPPI/iCEM/shooting reuse them)."""

    num_samples: int = 300
    num_elites: int = 30
    iterations: int = 30
    init_std: float = 1.0

    def __post_init__(self) -> None:
        if min(self.num_samples, self.num_elites, self.iterations) < 1:
            raise ValueError(f"planner budget must be positive, got {self}")
        if self.num_elites > self.num_samples:
            raise ValueError(f"num_elites {self.num_elites} > num_samples {self.num_samples}")
        if not self.init_std > 0:
            raise ValueError(f"init_std must be > 0, got {self.init_std}")

    def label(self) -> str:
        return f"{self.num_samples}/{self.num_elites}/{self.iterations}"


# The true simulator is ~30 us per env step in Python: 300 x 30 x 25 steps x 100
# plans would take hours, so the oracle runs with a smaller, stated budget.
ORACLE_PLANNER = PlannerConfig(num_samples=100, num_elites=10, iterations=10)

# CEM seeded by the proposal policy searches a narrower neighbourhood of it (the policy's
# validation error is ~0.6 std per z-scored action), so that the search stays where the
# world model was trained; same samples, elites and iterations as the protocol.
PROPOSAL_CEM_PLANNER = PlannerConfig(init_std=0.5)


def default_budget(model: str, planner: str) -> PlannerConfig:
    """The budget a run gets when no flag changes it: the oracle's smaller one, CEM-from-the-policy's
    narrower start, else the published 300 / 30 / 30."""
    if model == "oracle":
        return ORACLE_PLANNER
    return PROPOSAL_CEM_PLANNER if planner == "cem-policy" else PlannerConfig()


def budget_from_flags(model: str, planner: str, samples: int | None, elites: int | None,
                      iterations: int | None, init_std: float | None) -> PlannerConfig | None:
    """``--samples/--elites/--iterations/--init-std`` over :func:`default_budget`; None when none is
    given (the run then uses the default). Elites default to at most the samples."""
    if samples is None and elites is None and iterations is None and init_std is None:
        return None
    base = default_budget(model, planner)
    return PlannerConfig(num_samples=samples or base.num_samples,
                         num_elites=elites or min(base.num_elites, samples or base.num_elites),
                         iterations=iterations or base.iterations,
                         init_std=base.init_std if init_std is None else init_std)


@dataclass(frozen=True)
class LatentCostConfig:
    """Cost of a predicted latent state against the goal's, at the LAST predicted step.

    cost = slot_weight * MSE(slots) + proprio_weight * MSE(z-scored proprio).
    """

    slot_weight: float = 1.0
    proprio_weight: float = 1.0

    def __post_init__(self) -> None:
        if min(self.slot_weight, self.proprio_weight) < 0 or self.slot_weight + self.proprio_weight == 0:
            raise ValueError(f"cost weights must be >= 0 and not both 0, got {self}")


@dataclass(frozen=True)
class OracleCostConfig:
    """State-distance cost of the oracle: the success metric's errors in units of its thresholds."""

    pos_scale_px: float = SUCCESS_POS_PX
    angle_scale_rad: float = SUCCESS_ANGLE_RAD


@dataclass(frozen=True)
class RuntimeConfig:
    """How, not what: never changes a result."""

    device: str = "cpu"
    # Candidates per predictor call. None = auto: on CPU one call per problem, its history shared
    # by its candidates (measured 2x faster than one 15,000-candidate call: the working set stays
    # in cache); on CUDA 16,384 candidates per call.
    rollout_chunk: int | None = None
    encode_chunk: int = 512  # frames per encoder call
    workers: int = 1  # processes for the oracle's simulator rollouts
    # torch intra-op threads while evaluating. None = auto: 1 on CPU (the per-problem rollouts
    # are small ops; on a shared 2-core machine 2 contended threads ran them 10x slower), torch's
    # own setting on CUDA.
    threads: int | None = None


def config_dict(*configs: Any) -> dict[str, Any]:
    """Flat JSON-able view of several configs, keyed by class name."""
    return {type(c).__name__: dataclasses.asdict(c) for c in configs}


__all__ = ["ProtocolConfig", "PlannerConfig", "ORACLE_PLANNER", "PROPOSAL_CEM_PLANNER", "PROPOSAL_PLANNERS",
           "default_budget", "budget_from_flags", "LatentCostConfig", "OracleCostConfig",
           "RuntimeConfig", "PLANNER_NAMES", "MODEL_NAMES", "MODEL_FREE_PLANNERS", "config_dict"]
