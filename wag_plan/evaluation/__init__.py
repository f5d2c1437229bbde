"""Planning evaluation on PushT: the published protocol, the agents, the loop and the report.

    from wag_plan.evaluation import EvaluateOptions, evaluate
    summary = evaluate(EvaluateOptions(seeds=(0, 1, 2), checkpoint=Path("checkpoints/pusht")))

Where things are (docs/PROTOCOL.md describes the protocol in full):

* the protocol: ``config`` (every setting and its published default), ``episodes`` (start/goal
  sampling, the episode bundle, goal replay), ``protocol`` (what an agent and a world model are
  given and return);
* the agents: ``agents/`` (``baselines``: noop, random; ``latent``: a planner over a world
  model; ``oracle``, ``true_dynamics``: the simulator as the model; ``build``: which agent a run
  gets) and what they plan with, ``world_model/`` (a checkpoint as a world model, the costs);
* the loop: ``loop`` (one seed's episodes in lockstep, the simulator locked while agents plan);
* the run and the report: ``options`` (what to run), ``runner`` (``evaluate``), ``report/``
  (summaries and table, result files and resume, ``compare``, videos and frame strips);
* the command line: ``cli`` (evaluate, export-episodes) and ``removed`` (options that were
  measured to give nothing, and their errors).
"""

from wag_plan.evaluation.config import (LatentCostConfig, OracleCostConfig, PlannerConfig, ProtocolConfig,
                                        RuntimeConfig)
from wag_plan.evaluation.episodes import (EpisodeBundle, EvalEpisode, build_episodes, export_bundle, load_bundle,
                                          sample_start_rows, valid_start_rows)
from wag_plan.evaluation.protocol import (Agent, LatentState, LatentWorldModel, PlanningLeakError, PlanRequest,
                                          PrivilegedPlanRequest)
from wag_plan.evaluation.options import EvaluateOptions
from wag_plan.evaluation.runner import evaluate

__all__ = ["Agent", "EpisodeBundle", "EvalEpisode", "EvaluateOptions", "LatentCostConfig", "LatentState",
           "LatentWorldModel", "OracleCostConfig", "PlanRequest", "PlannerConfig", "PlanningLeakError",
           "PrivilegedPlanRequest", "ProtocolConfig", "RuntimeConfig", "build_episodes", "evaluate",
           "export_bundle", "load_bundle", "sample_start_rows", "valid_start_rows"]
