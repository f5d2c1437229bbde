"""Which agent a run plans with: one builder per model kind, picked from a table.

:func:`build_agent` returns the agent, the header that describes it in results.json (part of
the resume fingerprint) and the content digests of the checkpoint files it read. The
model-free lower bounds (noop, random) need no checkpoint; the latent models (wag, cjepa, mlp) load
the checkpoint's encoder and predictor; the simulator models (oracle, oracle-latent) plan with
the true simulator, the latent oracle through the checkpoint's encoder and latent cost.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from wag_plan.device import resolve_device
from wag_plan.evaluation.agents.baselines import NoopAgent, RandomAgent
from wag_plan.evaluation.agents.latent import LatentPlanningAgent, PlannerFactory
from wag_plan.evaluation.agents.oracle import OracleAgent
from wag_plan.evaluation.agents.planning import make_planner
from wag_plan.evaluation.agents.true_dynamics import TrueDynamicsLatentAgent
from wag_plan.evaluation.config import (PROPOSAL_PLANNERS, SIMULATOR_MODELS, LatentCostConfig, OracleCostConfig,
                                        PlannerConfig, default_budget)
from wag_plan.evaluation.episodes import EpisodeBundle
from wag_plan.evaluation.options import EvaluateOptions
from wag_plan.evaluation.report.store import file_digest
from wag_plan.evaluation.world_model.costs import LatentCost
from wag_plan.evaluation.world_model.ensemble import load_ensemble
from wag_plan.evaluation.world_model.latent_model import (ENCODER_FILE, PREDICTOR_FILES, PROPOSAL_FILE,
                                                          load_latent_model, load_proposal_for)
from wag_plan.evaluation.world_model.pose_cost import POSE_READOUT_FILE, PoseCost, PoseReadouts, pose_cost_header

# How both simulator models plan (the start of their results' oracle_note, part of the resume fingerprint).
SIMULATOR_PLANNING = "plans with the TRUE simulator on private worlds restored from the current snapshot"

Built = tuple[Any, dict[str, Any], dict[str, str]]
"""(agent, its results.json header entries, {checkpoint file: content digest})."""


def _action_stats(bundle: EpisodeBundle) -> tuple[np.ndarray, np.ndarray]:
    mean, std = bundle.meta.get("action_rel_mean"), bundle.meta.get("action_rel_std")
    if mean is None or std is None:
        raise ValueError("the episode bundle has no action statistics (its dataset's meta.json lacked stats)")
    return np.asarray(mean, dtype=np.float64), np.asarray(std, dtype=np.float64)


def build_agent(opts: EvaluateOptions, bundle: EpisodeBundle) -> Built:
    """The agent of ``opts``, the header describing it, and the content digests of the files it uses."""
    header: dict[str, Any] = {"planner": opts.planner}
    if opts.planner in LOWER_BOUNDS:
        agent, entries = LOWER_BOUNDS[opts.planner](opts, bundle)
        header.update(model="none", planner_budget="none", observation="none", **entries)
        return agent, header, {}
    if opts.planner == "policy" and opts.model in SIMULATOR_MODELS:
        raise ValueError(f"--planner policy executes the proposal policy without a model; run it with --model wag "
                         f"(--model {opts.model} takes --planner cem-policy: CEM in the simulator from the policy)")
    budget = opts.planner_config or default_budget(opts.model, opts.planner)
    if opts.planner == "policy":
        header.update(planner_budget="none (the proposal policy's actions, no search)")
    else:
        header.update(planner_budget=budget.label(), planner_config=budget.settings_of(opts.planner))
        make_planner(opts.planner, budget, 0)  # fail now, not after the first seed, on a bad name

    def factory(seed: int) -> Any:
        return make_planner(opts.planner, budget, seed)

    agent, entries, digests = BY_MODEL[opts.model](opts, bundle, budget, factory)
    header.update(entries)
    return agent, header, digests


def _noop(opts: EvaluateOptions, bundle: EpisodeBundle) -> tuple[Any, dict[str, Any]]:
    return NoopAgent(opts.protocol), {}


def _random(opts: EvaluateOptions, bundle: EpisodeBundle) -> tuple[Any, dict[str, Any]]:
    mean, std = _action_stats(bundle)
    return RandomAgent(opts.protocol, mean, std), {"random_actions": {"mean": mean.tolist(), "std": std.tolist()}}


def _latent(opts: EvaluateOptions, bundle: EpisodeBundle, budget: PlannerConfig, factory: PlannerFactory) -> Built:
    """WaG, C-JEPA or the MLP: the checkpoint's encoder and that predictor (``--planner policy``: no search)."""
    return _latent_agent(opts, bundle, opts.model, with_planner=opts.planner != "policy", factory=factory)


def _oracle(opts: EvaluateOptions, bundle: EpisodeBundle, budget: PlannerConfig, factory: PlannerFactory) -> Built:
    """The true simulator as the model, scored on the true state (from the proposal policy's actions
    for the -policy planners)."""
    mean, std = _action_stats(bundle)
    oracle_cost = OracleCostConfig(cost_over=opts.cost.cost_over, within_budget=opts.cost.within_budget)
    header: dict[str, Any] = dict(
        model="oracle", observation="simulator (privileged baseline)", oracle_cost=_cost_header(oracle_cost),
        oracle_note=(SIMULATOR_PLANNING + "; cost = pos_error/20 + angle_error/(pi/9) at the "
                     + ("last step" if oracle_cost.cost_over == "last" else "best step")
                     + ("; reduced sample budget (the simulator is slow)" if budget != PlannerConfig() else "")))
    start_from, digests = None, {}
    if opts.planner in PROPOSAL_PLANNERS:
        # The search starts from the policy of the checkpoint, which reads observations only.
        start_from, start_header, digests = _latent_agent(opts, bundle, "wag", with_planner=False)
        # Kept whole (how the policy is queried, its encoder): part of the resume fingerprint.
        header.update(start="the proposal policy of the checkpoint (from observations)", start_policy=start_header)
    agent = OracleAgent(factory, opts.protocol, mean, std, oracle_cost, workers=opts.runtime.workers,
                        start_from=start_from)
    return agent, header, digests


def _oracle_latent(opts: EvaluateOptions, bundle: EpisodeBundle, budget: PlannerConfig,
                   factory: PlannerFactory) -> Built:
    """The simulator's frames, encoded by the checkpoint's encoder and scored by its latent cost."""
    agent, header, digests = _latent_agent(opts, bundle, "wag", with_planner=True, factory=factory,
                                           true_dynamics=True)
    header.update(model="oracle-latent", observation="simulator (privileged baseline)",
                  oracle_note=(SIMULATOR_PLANNING + "; each candidate's simulated frame is rendered, encoded by the "
                               "checkpoint's encoder and scored by the latent cost against the goal image's "
                               "latents (the predictor is not used)"
                               + ("; reduced sample budget (the simulator and the encoder are slow)"
                                  if budget != PlannerConfig() else "")))
    return agent, header, digests


# --planner of the model-free lower bounds -> (opts, bundle) -> (agent, header entries).
LOWER_BOUNDS: dict[str, Callable[[EvaluateOptions, EpisodeBundle], tuple[Any, dict[str, Any]]]] = {
    "noop": _noop, "random": _random}
# --model -> (opts, bundle, budget, planner factory) -> (agent, header entries, digests).
BY_MODEL: dict[str, Callable[[EvaluateOptions, EpisodeBundle, PlannerConfig, PlannerFactory], Built]] = {
    "wag": _latent, "cjepa": _latent, "mlp": _latent, "oracle": _oracle, "oracle-latent": _oracle_latent}


def _cost_header(cost: LatentCostConfig | OracleCostConfig) -> dict[str, Any]:
    """A cost's settings as results record them; uniform slot weights and an unset
    ``within_budget`` are left out, so runs made before those existed keep their fingerprint
    (and resume)."""
    entries = dataclasses.asdict(cost)
    if "slot_weights" in entries:  # the latent cost's only
        if entries["slot_weights"] is None:
            del entries["slot_weights"]
        else:
            entries["slot_weights"] = list(entries["slot_weights"])
    if not entries["within_budget"]:
        del entries["within_budget"]
    if entries.get("space") == "latent":
        del entries["space"]
    return entries


def _latent_agent(opts: EvaluateOptions, bundle: EpisodeBundle, model_name: str, with_planner: bool,
                  factory: PlannerFactory | None = None,
                  true_dynamics: bool = False) -> tuple[LatentPlanningAgent, dict[str, Any], dict[str, str]]:
    """The latent world-model agent of the checkpoint (its proposal loaded for the proposal planners),
    its header entries and the digests of its files; with ``true_dynamics`` the latent oracle, which
    plans with the checkpoint's encoder and cost on the simulator's frames instead of the predictor."""
    protocol = opts.protocol
    header: dict[str, Any] = {}
    device = resolve_device(opts.runtime.device)
    model = load_latent_model(opts.checkpoint, model_name, device, opts.runtime.encode_chunk)
    encoder_size = getattr(getattr(model.encoder, "config", None), "image_size", None)
    if encoder_size is not None and not model.observes_state and int(encoder_size) != bundle.render_size:
        raise ValueError(f"mismatched checkpoint: the encoder reads {encoder_size} px frames but the episode "
                         f"bundle renders {bundle.render_size} px")
    root = Path(opts.checkpoint)
    digests = {ENCODER_FILE: file_digest(root / ENCODER_FILE),
               PREDICTOR_FILES[model_name]: file_digest(root / PREDICTOR_FILES[model_name])}
    header.update(model=model_name, observation="state (upper-bound ablation)" if model.observes_state else "pixels",
                  # Rollouts are float32 since --precision went (evaluation.removed); still recorded, so
                  # that results written before keep their fingerprint and resume.
                  cost=_cost_header(opts.cost), rollout_precision="float32",
                  device=str(device), encoder_kind=getattr(model.encoder, "kind", None))
    if opts.ensemble:
        model = load_ensemble(model, opts.ensemble, model_name, device)
        # Listed only when given, so the fingerprints of single-model results stay as they were.
        header.update(ensemble={"predictors": [PREDICTOR_FILES[model_name], *map(str, opts.ensemble)],
                                "cost": "the mean of the members' latent costs"})
        digests.update({f"ensemble_{i}": file_digest(Path(p)) for i, p in enumerate(opts.ensemble, start=1)})
    proposal = None
    if opts.planner in PROPOSAL_PLANNERS:
        proposal = load_proposal_for(root, model, protocol, device, opts.proposal_query)
        digests[PROPOSAL_FILE] = file_digest(root / PROPOSAL_FILE)
        if proposal.policy.config.horizon_conditioned:
            header.update(proposal_query=dataclasses.asdict(opts.proposal_query))
    slot_scale = float(getattr(model, "slot_cost_scale", 1.0))
    latent_cost = LatentCost(opts.cost, slot_scale=slot_scale)
    latent_cost.check_slots(model.predictor.config.n_slots)
    if slot_scale != 1.0:  # recorded only where it applies: older results keep their fingerprint
        header["cost"] = {**header["cost"], "slot_scale": slot_scale,
                          "slot_scale_note": "the encoder's slots are a pose metric: the slot term is the squared "
                                             "pose error in success-threshold units (n_slots * slot_dim * slot_std^2 "
                                             "times the normalised slots' MSE)"}
    if opts.cost.space == "pose":
        latent_cost = _pose_cost(opts, model, device, true_dynamics)
        digests[POSE_READOUT_FILE] = file_digest(root / POSE_READOUT_FILE)
        header["cost"] = {**header["cost"], **pose_cost_header(latent_cost.readouts)}
    if true_dynamics:
        agent: LatentPlanningAgent = TrueDynamicsLatentAgent(model, factory, latent_cost, protocol, bundle.render_size,
                                                             bundle.with_target, opts.runtime, proposal)
    else:
        agent = LatentPlanningAgent(model, factory if with_planner else None, latent_cost,
                                    protocol, opts.runtime, name=model_name, proposal=proposal)
    return agent, header, digests


def _pose_cost(opts: EvaluateOptions, model: Any, device: torch.device,
               true_dynamics: bool) -> PoseCost:
    """The pose cost of the checkpoint's readouts, checked against its encoder and predictor."""
    path = Path(opts.checkpoint) / POSE_READOUT_FILE
    if not path.is_file():
        raise FileNotFoundError(f"--cost pose needs {path}: fit it with `wag-plan lab fit-pose-readout --checkpoint "
                                f"{opts.checkpoint} --data DATASET` (the dataset the predictor was trained on)")
    readouts = PoseReadouts.load(path)
    cfg = model.predictor.config
    readouts.check_fits(path, model.encoder.encoder_hash(), file_digest(Path(opts.checkpoint) / PREDICTOR_FILES["wag"]),
                        cfg.n_slots, cfg.slot_dim)
    # The latent oracle scores encoded simulator frames: those are read like the goal image.
    return PoseCost(opts.cost, readouts, device, step_readout="encoder" if true_dynamics else "predicted")
