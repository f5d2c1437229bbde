"""What ``wag-plan evaluate`` runs: :class:`EvaluateOptions`, checked when it is made."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from wag_plan.evaluation.config import (MODEL_FREE_PLANNERS, MODEL_NAMES, PLANNER_NAMES, SIMULATOR_MODELS,
                                        LatentCostConfig, PlannerConfig, ProposalQueryConfig, ProtocolConfig,
                                        RuntimeConfig)
from wag_plan.evaluation.removed import check_planner_name
from wag_plan.evaluation.world_model.latent_model import BUNDLE_FILE


@dataclass(frozen=True)
class EvaluateOptions:
    """What to evaluate and where to write it. ``planner_config`` None = the model's default
    budget (300/30/30, or :data:`ORACLE_PLANNER` for the oracle)."""

    seeds: tuple[int, ...] = (0, 1, 2)
    checkpoint: Path = Path("checkpoints/pusht")
    episodes_file: Path | None = None
    model: str = "wag"
    planner: str = "cem"
    out: Path | None = None
    video: Path | None = None
    video_episodes: int = 4
    # Replay the executed episodes into a dataset here (`wag-plan train --extra-data`).
    record: Path | None = None
    # With ``record``: plan and act on to the step budget after an episode's success, so that short
    # successful episodes also yield training windows (success still counts at its first step).
    record_past_success: bool = False
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    planner_config: PlannerConfig | None = None
    cost: LatentCostConfig = field(default_factory=LatentCostConfig)
    proposal_query: ProposalQueryConfig = field(default_factory=ProposalQueryConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    # More predictors (.pt files trained on the checkpoint's encoder's slots): the latent cost
    # becomes the mean over the checkpoint's predictor and these (evaluation.world_model.ensemble).
    ensemble: tuple[Path, ...] = ()
    resume: bool = True
    progress: bool = True

    def __post_init__(self) -> None:
        check_planner_name(self.planner)
        if self.planner not in PLANNER_NAMES:
            raise ValueError(f"unknown planner {self.planner!r}; choose one of {', '.join(PLANNER_NAMES)}")
        if self.model not in MODEL_NAMES:
            raise ValueError(f"unknown model {self.model!r}; choose one of {', '.join(MODEL_NAMES)}")
        if not self.seeds:
            raise ValueError("give at least one seed")
        if self.record_past_success and self.record is None:
            raise ValueError("--record-past-success runs episodes past their success only to record the whole "
                             "budget; give --record DIR as well")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds repeat: {self.seeds}")
        if self.ensemble and (self.model in SIMULATOR_MODELS or self.planner in MODEL_FREE_PLANNERS):
            raise ValueError(f"--ensemble averages the latent cost of several predictors, but --model {self.model} "
                             f"--planner {self.planner} scores no plan with a latent model; drop --ensemble")
        if self.cost.space == "pose":
            self._check_pose_cost_is_read()

    def _check_pose_cost_is_read(self) -> None:
        """Refuse ``--cost pose`` where no plan is scored with it, rather than demand its readout
        file (and fingerprint it) for nothing. ``--planner policy`` is refused in ``evaluate`` only:
        check-exploitation ranks the policy's neighbours with the cost."""
        if self.model == "oracle" or self.planner in MODEL_FREE_PLANNERS:
            raise ValueError(f"--cost pose scores latent rollouts, but --model {self.model} --planner {self.planner} "
                             "scores none (the oracle plans on the true state's cost); drop --cost pose")
        if self.model in ("cjepa", "mlp"):
            raise ValueError("--cost pose reads the WaG predictor's rollouts; its readouts are not fitted for "
                             f"--model {self.model}")
        if self.ensemble:
            raise ValueError("--cost pose has a readout fitted on one predictor's rollouts; drop --ensemble")

    @property
    def model_free(self) -> bool:
        return self.planner in MODEL_FREE_PLANNERS

    def default_out(self) -> Path:
        name = self.planner if self.model_free else f"{self.model}-{self.planner}"
        return Path("results") / f"evaluate-{name}"



def episodes_path(opts: EvaluateOptions) -> Path:
    """The episode bundle a run reads: ``--episodes-file``, or the checkpoint's own."""
    return Path(opts.episodes_file) if opts.episodes_file is not None else Path(opts.checkpoint) / BUNDLE_FILE
