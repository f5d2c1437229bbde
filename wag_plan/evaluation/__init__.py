"""Planning evaluation on PushT: the published protocol, the agents, the oracle and the report.

    from wag_plan.evaluation import EvaluateOptions, evaluate
    summary = evaluate(EvaluateOptions(seeds=(0, 1, 2), checkpoint=Path("checkpoints/pusht")))

Modules: ``config`` (all protocol defaults), ``episodes`` (start/goal sampling, the
episode bundle, goal replay), ``protocol`` (the agent / world-model interfaces),
``loop`` (lockstep episodes with a guarded env), ``agents`` (noop, random, latent
CEM), ``oracle`` (the simulator as the model), ``latent_model`` (encoder +
predictor adapter), ``ensemble`` (several predictors, their mean cost), ``costs``, ``report``, ``store`` (resume), ``video``, ``cli``.
"""

from wag_plan.evaluation.config import (LatentCostConfig, OracleCostConfig, PlannerConfig, ProtocolConfig,
                                        RuntimeConfig)
from wag_plan.evaluation.episodes import (EpisodeBundle, EvalEpisode, build_episodes, export_bundle, load_bundle,
                                          sample_start_rows, valid_start_rows)
from wag_plan.evaluation.protocol import (Agent, LatentState, LatentWorldModel, PlanningLeakError, PlanRequest,
                                          PrivilegedPlanRequest)
from wag_plan.evaluation.runner import EvaluateOptions, evaluate

__all__ = ["Agent", "EpisodeBundle", "EvalEpisode", "EvaluateOptions", "LatentCostConfig", "LatentState",
           "LatentWorldModel", "OracleCostConfig", "PlanRequest", "PlannerConfig", "PlanningLeakError",
           "PrivilegedPlanRequest", "ProtocolConfig", "RuntimeConfig", "build_episodes", "evaluate",
           "export_bundle", "load_bundle", "sample_start_rows", "valid_start_rows"]
