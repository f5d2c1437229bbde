"""``evaluate(options)``: everything ``wag-plan evaluate`` does, callable from Python."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from wag_plan.device import apply_threads, resolve_device
from wag_plan.evaluation.agents import LatentPlanningAgent, NoopAgent, RandomAgent
from wag_plan.evaluation.config import (MODEL_FREE_PLANNERS, MODEL_NAMES, PLANNER_NAMES, PROPOSAL_PLANNERS,
                                        SIMULATOR_MODELS, LatentCostConfig, OracleCostConfig, PlannerConfig,
                                        ProposalQueryConfig, ProtocolConfig, RuntimeConfig, default_budget)
from wag_plan.evaluation.removed import check_planner_name
from wag_plan.evaluation.costs import LatentCost
from wag_plan.evaluation.ensemble import load_ensemble
from wag_plan.evaluation.pose_cost import POSE_READOUT_FILE, PoseCost, PoseReadouts, pose_cost_header
from wag_plan.evaluation.episodes import EpisodeBundle, build_episodes, load_bundle, valid_start_rows
from wag_plan.evaluation.latent_model import (BUNDLE_FILE, ENCODER_FILE, PREDICTOR_FILES, PROPOSAL_FILE,
                                              load_latent_model, load_proposal_for)
from wag_plan.evaluation.loop import run_seed
from wag_plan.evaluation.oracle import OracleAgent
from wag_plan.evaluation.planning import make_planner
from wag_plan.evaluation.report import format_table, overall_summary, seed_summary
from wag_plan.evaluation.store import ResultStore, file_digest
from wag_plan.evaluation.true_dynamics import TrueDynamicsLatentAgent

HISTORY_PADDING = ("episode start: missing history frames repeat the start frame, missing actions are the "
                   "zero relative action (the agent stood still), z-scored by the model; the repeated frames "
                   "keep the start's proprio, velocity included, so a moving start is padded with a history "
                   "no still agent would give")
# How both simulator models plan (the start of their results' oracle_note, part of the resume fingerprint).
SIMULATOR_PLANNING = "plans with the TRUE simulator on private worlds restored from the current snapshot"
GOAL_REPLAY = ("goal = the recorded start snapshot restored exactly, then the goal_offset (25) recorded absolute targets "
               "(action_abs, the values the collector executed) replayed in an absolute-mode env; goal image "
               "rendered from it at the dataset's render settings, goal proprio from its state")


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
    # becomes the mean over the checkpoint's predictor and these (evaluation.ensemble).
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
        if self.model == "cjepa":
            raise ValueError("--cost pose reads the WaG predictor's rollouts; its readouts are not fitted for "
                             "--model cjepa")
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


def _action_stats(bundle: EpisodeBundle) -> tuple[np.ndarray, np.ndarray]:
    mean, std = bundle.meta.get("action_rel_mean"), bundle.meta.get("action_rel_std")
    if mean is None or std is None:
        raise ValueError("the episode bundle has no action statistics (its dataset's meta.json lacked stats)")
    return np.asarray(mean, dtype=np.float64), np.asarray(std, dtype=np.float64)


def build_agent(opts: EvaluateOptions, bundle: EpisodeBundle) -> tuple[Any, dict[str, Any], dict[str, str]]:
    """The agent, the header describing it, and the content digests of the files it uses."""
    protocol = opts.protocol
    digests: dict[str, str] = {}
    header: dict[str, Any] = {"planner": opts.planner}
    if opts.planner == "noop":
        header.update(model="none", planner_budget="none", observation="none")
        return NoopAgent(protocol), header, digests
    if opts.planner == "random":
        mean, std = _action_stats(bundle)
        header.update(model="none", planner_budget="none", observation="none",
                      random_actions={"mean": mean.tolist(), "std": std.tolist()})
        return RandomAgent(protocol, mean, std), header, digests
    if opts.planner == "policy" and opts.model in SIMULATOR_MODELS:
        raise ValueError(f"--planner policy executes the proposal policy without a model; run it with --model wag "
                         f"(--model {opts.model} takes --planner cem-policy: CEM in the simulator from the policy)")
    budget = opts.planner_config or default_budget(opts.model, opts.planner)
    if opts.planner == "policy":
        header.update(planner_budget="none (the proposal policy's actions, no search)")
    else:
        header.update(planner_budget=budget.label(), planner_config=budget.settings_of(opts.planner))

    def factory(seed: int) -> Any:
        return make_planner(opts.planner, budget, seed)

    if opts.planner != "policy":
        make_planner(opts.planner, budget, 0)  # fail now, not after the first seed, on a bad name
    if opts.model == "oracle":
        mean, std = _action_stats(bundle)
        oracle_cost = OracleCostConfig(cost_over=opts.cost.cost_over, within_budget=opts.cost.within_budget)
        header.update(model="oracle", observation="simulator (privileged baseline)",
                      oracle_cost=_cost_header(oracle_cost),
                      oracle_note=(SIMULATOR_PLANNING + "; cost = pos_error/20 + angle_error/(pi/9) at the "
                                   + ("last step" if oracle_cost.cost_over == "last" else "best step")
                                   + ("; reduced sample budget (the simulator is slow)" if budget != PlannerConfig()
                                      else "")))
        start_from = None
        if opts.planner in PROPOSAL_PLANNERS:
            # The search starts from the policy of the checkpoint, which reads observations only.
            start_from, start_header, digests = _latent_agent(opts, bundle, "wag", with_planner=False)
            # Kept whole (how the policy is queried, its encoder): part of the resume fingerprint.
            header.update(start="the proposal policy of the checkpoint (from observations)",
                          start_policy=start_header)
        agent = OracleAgent(factory, protocol, mean, std, oracle_cost, workers=opts.runtime.workers,
                            start_from=start_from)
        return agent, header, digests
    if opts.model == "oracle-latent":
        agent, latent_header, digests = _latent_agent(opts, bundle, "wag", with_planner=True, factory=factory,
                                                      true_dynamics=True)
        header.update(latent_header)
        header.update(model="oracle-latent", observation="simulator (privileged baseline)",
                      oracle_note=(SIMULATOR_PLANNING + "; each candidate's simulated frame is rendered, encoded by the "
                                   "checkpoint's encoder and scored by the latent cost against the goal image's "
                                   "latents (the predictor is not used)"
                                   + ("; reduced sample budget (the simulator and the encoder are slow)"
                                      if budget != PlannerConfig() else "")))
        return agent, header, digests
    agent, latent_header, digests = _latent_agent(opts, bundle, opts.model, with_planner=opts.planner != "policy",
                                                  factory=factory)
    header.update(latent_header)
    return agent, header, digests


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
                  factory: Any = None,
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
        raise FileNotFoundError(f"--cost pose needs {path}: fit it with `wag-plan fit-pose-readout --checkpoint "
                                f"{opts.checkpoint} --data DATASET` (the dataset the predictor was trained on)")
    readouts = PoseReadouts.load(path)
    cfg = model.predictor.config
    readouts.check_fits(path, model.encoder.encoder_hash(), file_digest(Path(opts.checkpoint) / PREDICTOR_FILES["wag"]),
                        cfg.n_slots, cfg.slot_dim)
    # The latent oracle scores encoded simulator frames: those are read like the goal image.
    return PoseCost(opts.cost, readouts, device, step_readout="encoder" if true_dynamics else "predicted")


def evaluate(opts: EvaluateOptions, log: Any = print) -> dict[str, Any]:
    """Run (or resume) the evaluation; print the table; write ``OUT/results.json``. Returns the summary."""
    t0 = time.perf_counter()
    # Refused here, not in EvaluateOptions: check-exploitation ranks the policy's neighbours with these costs.
    unscored = [flag for flag, given in (("--ensemble", bool(opts.ensemble)), ("--cost pose", opts.cost.space == "pose"))
                if given]
    if opts.planner == "policy" and unscored:
        raise ValueError(f"--planner policy executes the proposal policy's actions and scores none, so "
                         f"{' and '.join(unscored)} would change nothing; drop {'it' if len(unscored) == 1 else 'them'} "
                         "or choose a planner that searches (e.g. icem-policy)")
    protocol = opts.protocol
    bundle_path = episodes_path(opts)
    bundle = load_bundle(bundle_path)
    n_rows = len(valid_start_rows(bundle.episode_ends, protocol.goal_offset))
    if protocol.episodes_per_seed > n_rows:
        raise ValueError(f"--episodes {protocol.episodes_per_seed} is more than the {n_rows} start rows "
                         f"(with a goal {protocol.goal_offset} steps ahead) of {bundle_path}")
    old_threads = torch.get_num_threads()
    apply_threads(opts.runtime.threads)  # None leaves torch's own (one per core); below 1 is refused
    try:
        agent, header, digests = build_agent(opts, bundle)
        with torch.inference_mode():
            return _evaluate(opts, bundle, bundle_path, agent, header, digests, t0, log)
    finally:
        torch.set_num_threads(old_threads)


def _evaluate(opts: EvaluateOptions, bundle: EpisodeBundle, bundle_path: Path, agent: Any, header: dict[str, Any],
              digests: dict[str, str], t0: float, log: Any) -> dict[str, Any]:
    from tqdm import tqdm

    protocol = opts.protocol
    header = {"kind": "wag_plan_evaluation", **header, "checkpoint": str(opts.checkpoint),
              "episodes_file": str(bundle_path), "protocol": dataclasses.asdict(protocol),
              "history_padding": HISTORY_PADDING, "goal_replay": GOAL_REPLAY,
              "success": "pos_error (agent + block xy, L2) < 20 px and angle_error < pi/9 at ANY step 0..budget"}
    if opts.record_past_success:  # other final errors, so another result (absent: older fingerprints hold)
        header["runs_past_success"] = True
    fingerprint = {k: v for k, v in header.items() if k not in ("device", "checkpoint", "episodes_file")}
    fingerprint["files"] = {**digests, BUNDLE_FILE: file_digest(bundle_path)}
    out = Path(opts.out) if opts.out is not None else opts.default_out()
    store = ResultStore(out, fingerprint, resume=opts.resume)
    results, videos_done = [], opts.video is None
    if opts.record is not None:
        from wag_plan.data.record import check_record_target, has_seed_episodes

        check_record_target(opts.record)
        unrecorded = [s for s in opts.seeds if store.load_seed(s) is not None and not has_seed_episodes(opts.record, s)]
        if unrecorded:
            raise ValueError(f"seeds {unrecorded} are resumed from {out} but were run without --record {opts.record}, "
                             "so their executed actions are gone; pass --no-resume or another --out")
    if not videos_done:
        from wag_plan.evaluation.video import check_video_writable

        check_video_writable(Path(opts.video))
    try:
        for seed in opts.seeds:
            saved = store.load_seed(seed)
            if saved is not None:
                log(f"seed {seed}: resumed from {store.seed_path(seed)}")
                results.append(saved)
                continue
            episodes = build_episodes(bundle, seed, protocol.episodes_per_seed, protocol.goal_offset)
            with tqdm(total=protocol.budget_steps, desc=f"seed {seed}", unit="step", disable=not opts.progress,
                      leave=True) as bar:
                def on_step(done: int, successes: int) -> None:
                    bar.n = done
                    bar.set_postfix(success=f"{successes}/{len(episodes)}", refresh=False)
                    bar.refresh()

                outcome = run_seed(episodes, agent, protocol, bundle.render_size, bundle.with_target, seed, on_step,
                                   run_past_success=opts.record_past_success)
            result = seed_summary(seed, outcome)
            if opts.record is not None:
                _save_executed(opts.record, seed, outcome)
            # Per seed: a resumed run may have planned its earlier seeds on another device.
            result["device"] = header.get("device", "cpu")
            trace = getattr(agent, "cost_trace", None)
            if trace is not None:
                result["cost_over_iterations"] = trace.pop()
            store.save_seed(seed, result)
            results.append(result)
            if not videos_done:
                from wag_plan.evaluation.video import write_videos

                paths = write_videos(Path(opts.video), outcome, agent, protocol, opts.video_episodes,
                                     bundle.render_size, bundle.with_target)
                log(f"videos: {len(paths)} written to {opts.video}")
                videos_done = True
    finally:
        close = getattr(agent, "close", None)
        if close is not None:
            close()
    if not videos_done:
        log("videos: every seed was resumed, so no episode was run to film; pass --no-resume to film one")
    summary = overall_summary(results, header, time.perf_counter() - t0)
    path = store.save_results(summary)
    log(format_table(summary))
    log(f"results: {path}")
    if opts.record is not None:
        _write_record(opts, header, bundle.render_size, log)
    return summary


def _save_executed(record: Path, seed: int, outcome: Any) -> None:
    from wag_plan.data.record import ExecutedEpisode, save_seed_episodes

    save_seed_episodes(record, seed, [
        ExecutedEpisode(ep.start_sim, np.asarray(tr.actions, np.float32).reshape(-1, 2), ep.goal_state)
        for ep, tr in zip(outcome.episodes, outcome.traces)])


def _write_record(opts: EvaluateOptions, header: dict[str, Any], render_size: int, log: Any) -> None:
    from wag_plan.data.record import load_seed_episodes, record_dataset

    episodes = [e for seed in opts.seeds for e in load_seed_episodes(opts.record, seed)]
    source = {"seed": opts.seeds[0], "seeds": list(opts.seeds), "checkpoint": str(opts.checkpoint),
              "episodes_file": header["episodes_file"], "model": opts.model, "planner": opts.planner,
              "planner_budget": header.get("planner_budget"), "protocol": header["protocol"]}
    meta = record_dataset(episodes, opts.record, render_size, source)
    log(f"recorded {len(episodes)} executed episodes ({meta['splits']['train']['steps']} train + "
        f"{meta['splits']['val']['steps']} val rows) in {opts.record}")
