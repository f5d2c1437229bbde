"""Latent predictors over object slots: World-as-Graph (WaG), the C-JEPA baseline and the MLP baseline.

Planner usage::

    from wag_plan.model import load_predictor
    loaded = load_predictor("runs/wag/best.pt")          # eval mode, on CPU
    with torch.inference_mode():
        out = loaded.predictor.rollout(hist_slots, hist_proprio, hist_actions, candidates)
    cost = ((out.slots[:, -1] - goal_slots) ** 2).mean((-1, -2)) \\
        + w * ((out.proprio[:, -1] - goal_proprio) ** 2).mean(-1)

Slots, proprio and actions are normalised with ``loaded.stats`` (``normalize_slots``, ``normalize_proprio``,
``normalize_actions``, ``denormalize_actions``).
"""

from wag_plan.model.checkpoint import LoadedPredictor, build_predictor, checkpoint_dict, load_predictor
from wag_plan.model.cjepa import CJepaPredictor
from wag_plan.model.config import CJepaConfig, MlpConfig, PredictorConfig, WagConfig, config_from_dict
from wag_plan.model.graph import CompleteGraph, Graph, KnnGraph, UniformIidGraph, UniformSubsetGraph
from wag_plan.model.masking import (BatchShard, CentralityMasker, MaskToken, NoMasker, RandomMasker,
                                    TemporalDynamicsMasker)
from wag_plan.model.memory_predictor import DirectFuturePredictor, MemoryPredictor
from wag_plan.model.mlp import MlpPredictor
from wag_plan.model.normalization import NormStats
from wag_plan.model.rollout import LatentPredictor, LossParts, Rollout, WindowBatch
from wag_plan.model.tgnn import (EdgeMlpGnn, NeighbourMean, NodeGru, ResidualNodeUpdate, TemporalGnn,
                                 TransitionEncoder)
from wag_plan.model.wag import WagPredictor

__all__ = [
    "BatchShard", "CJepaConfig", "CJepaPredictor", "CentralityMasker", "CompleteGraph", "DirectFuturePredictor",
    "Graph", "KnnGraph", "LatentPredictor", "LoadedPredictor", "LossParts", "MaskToken", "MemoryPredictor",
    "MlpConfig", "MlpPredictor",
    "EdgeMlpGnn", "NeighbourMean", "NoMasker", "NodeGru", "NormStats", "PredictorConfig", "RandomMasker",
    "ResidualNodeUpdate", "Rollout",
    "TemporalDynamicsMasker", "TemporalGnn", "TransitionEncoder", "UniformIidGraph", "UniformSubsetGraph",
    "WagConfig", "WagPredictor", "WindowBatch", "build_predictor", "checkpoint_dict", "config_from_dict",
    "load_predictor",
]
