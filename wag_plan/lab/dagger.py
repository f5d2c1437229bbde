"""DAgger for the proposal policy: the states the policy itself reaches, labelled by a teacher.

The policy is trained on the expert's hindsight goals, so replanned every block it
drifts into states the expert never visited, where nothing tells it how to recover
(its failures end with the agent placed and the block off, README). Here the policy
runs the evaluation loop on train-split problems, and at every plan a teacher, the
oracle with the same search from the policy (CEM in the true simulator, privileged),
plans from the state the policy reached. Its first block becomes a training target
for the policy's input at that state (``wag-plan train-proposal --labels DIR``), as in
DAgger (Ross et al., 2011). What is executed is the policy's plan, or with probability
``beta`` per plan the teacher's (DAgger's mixture).

The simulator is read only to label training data, never by the policy: it plans from
the same observation-only request as in evaluation (the teacher gets the snapshots, as
the oracle does). Use train-split problems (``wag-plan export-episodes --split train``),
so the labels hold no evaluation episode.

Labels are written per seed (``OUT/labels_seed_S.npz``, atomically), so an interrupted
run resumes with the seeds it has not finished; their format, which train-proposal reads,
is ``wag_plan.proposal.teacher_labels``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from wag_plan.atomic_io import write_json_atomic
from wag_plan.evaluation.protocol import PlanRequest, PrivilegedPlanRequest
from wag_plan.proposal.teacher_labels import LABELS_CONFIG, LABELS_KIND, TeacherLabels, labels_path


@dataclass(frozen=True)
class DaggerConfig:
    """beta: probability per (episode, plan) that the teacher's plan is executed instead of the
    policy's (0 = the policy's own state distribution, DAgger's later rounds); label_blocks:
    leading blocks of each teacher plan kept as the target (1: the block a closed loop executes;
    the teacher is scored at its best step, so its later blocks may wander past the goal)."""

    beta: float = 0.0
    label_blocks: int = 1

    def __post_init__(self) -> None:
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"beta must lie in [0, 1], got {self.beta}")
        if self.label_blocks < 1:
            raise ValueError(f"label_blocks must be >= 1, got {self.label_blocks}")


class _PolicyPlanOfThisCall:
    """The teacher's start while the labeller plans: the policy's plan the labeller has just
    computed from the same request, so the teacher does not encode the frames and query the
    policy a second time."""

    def __init__(self, learner: Any) -> None:
        self.learner, self.observes_state = learner, learner.observes_state
        self.plan_rel: np.ndarray | None = None

    def reset(self, seed: int) -> None:
        self.learner.reset(seed)

    def plan(self, request: PlanRequest, plan_index: int) -> np.ndarray:
        if self.plan_rel is None or len(self.plan_rel) != request.n:
            raise RuntimeError("the teacher planned outside LabellingAgent.plan")
        return self.plan_rel


class LabellingAgent:
    """Executes the proposal policy (or, with probability ``beta``, the teacher) and keeps, for
    every planned episode, the policy's input and the teacher's leading blocks.

    teacher: an :class:`~wag_plan.evaluation.oracle.OracleAgent` whose ``start_from`` is the
    policy-only latent agent (``evaluate --model oracle --planner cem-policy`` builds one); the
    labeller takes that start over (it hands the teacher the policy's plan it computed itself).
    """

    name = "dagger"
    privileged = True

    def __init__(self, teacher: Any, config: DaggerConfig = DaggerConfig()) -> None:
        learner = getattr(teacher, "start_from", None)
        if learner is None or getattr(learner, "proposal", None) is None or learner.planner_factory is not None:
            raise ValueError("the teacher must start its search from the proposal policy (an oracle built with "
                             "--planner cem-policy or icem-policy)")
        if config.label_blocks > learner.protocol.horizon:
            raise ValueError(f"label_blocks {config.label_blocks} is more than the plan's {learner.protocol.horizon}")
        self.teacher, self.learner, self.config = teacher, learner, config
        self._start = teacher.start_from = _PolicyPlanOfThisCall(learner)
        self.observes_state = bool(teacher.observes_state)
        self.seed = 0
        self._rows: list[TeacherLabels] = []

    def reset(self, seed: int) -> None:
        self.seed = int(seed)
        self.teacher.reset(seed)

    def pop_labels(self) -> TeacherLabels:
        labels, self._rows = TeacherLabels.concat(self._rows), []
        return labels

    def plan(self, request: PlanRequest, plan_index: int) -> np.ndarray:
        if not isinstance(request, PrivilegedPlanRequest):
            raise TypeError("the labelling agent needs a PrivilegedPlanRequest (its teacher reads the simulator)")
        learner, proto = self.learner, self.learner.protocol
        observed = request.observations_only()
        steps_done = proto.budget_steps - np.asarray(request.steps_left, dtype=np.int64)
        with torch.inference_mode():
            history, _, goal = learner.encode_request(observed)
            current = history.take_time(-1)
            mine = learner.proposal(current, goal, steps_done).float()  # (n, H, 2 f) z-scored
        n, steps = request.n, proto.horizon * proto.frameskip
        learner_rel = learner.model.denormalize_actions(mine).reshape(n, steps, 2)
        self._start.plan_rel = learner_rel
        try:
            teacher_rel = np.asarray(self.teacher.plan(request, plan_index), dtype=np.float64)
        finally:
            self._start.plan_rel = None
        teacher_tokens = learner.model.normalize_actions(teacher_rel.reshape(n, proto.horizon, proto.frameskip, 2))
        self._rows.append(TeacherLabels(
            slots=current.slots.cpu().numpy().astype(np.float32), proprio=current.proprio.cpu().numpy().astype(np.float32),
            goal_slots=goal.slots.cpu().numpy().astype(np.float32), goal_proprio=goal.proprio.cpu().numpy().astype(np.float32),
            blocks_to_goal=learner.proposal.blocks_to_goal(steps_done),
            actions=teacher_tokens[:, :self.config.label_blocks].cpu().numpy().astype(np.float32)))
        chosen = learner_rel.copy()
        for row, pid in enumerate(request.problem_ids):
            # Named by (seed, plan, episode): the same choice whichever episodes share the batch.
            if np.random.default_rng([self.seed, plan_index, int(pid), 7]).random() < self.config.beta:
                chosen[row] = teacher_rel[row]
        return chosen

    def close(self) -> None:
        self.teacher.close()


def label_proposal(opts: Any, config: DaggerConfig, out: Path, log: Any = print) -> dict[str, Any]:
    """Run the policy on ``opts.seeds`` of ``opts.episodes_file`` (an ``EvaluateOptions`` with
    ``model="oracle"`` and a proposal planner: the teacher) and write the labels to ``out``.
    Returns the summary that ``OUT/labels.json`` holds."""
    from tqdm import tqdm

    from wag_plan.evaluation.episodes import build_episodes, load_bundle
    from wag_plan.evaluation.loop import run_seed
    from wag_plan.evaluation.agents.build import build_agent
    from wag_plan.evaluation.options import episodes_path

    if opts.model != "oracle":
        raise ValueError(f"the teacher is the oracle (--model oracle), got --model {opts.model}")
    t0 = time.perf_counter()
    bundle_path = episodes_path(opts)
    bundle = load_bundle(bundle_path)
    if bundle.meta.get("split") == "val":
        raise ValueError(f"{bundle_path} holds val-split problems, which evaluation draws from; label train-split "
                         "ones (`wag-plan export-episodes --split train --window-seeds ...`)")
    teacher, header, _ = build_agent(opts, bundle)
    agent = LabellingAgent(teacher, config)
    learner = agent.learner
    setting = {"kind": LABELS_KIND, "teacher": header, "dagger": dataclasses.asdict(config),
               "protocol": dataclasses.asdict(opts.protocol), "episodes_file": str(bundle_path),
               "encoder_hash": learner.model.encoder.encoder_hash(), "norm_stats": learner.model.stats.to_dict()}
    config_path = Path(out) / LABELS_CONFIG
    if config_path.is_file():
        saved = json.loads(config_path.read_text())
        if saved.get("setting") != json.loads(json.dumps(setting)):
            raise ValueError(f"{out} holds labels made with other settings; choose another --out")
        seeds_done: dict[str, Any] = dict(saved.get("seeds", {}))
    else:
        seeds_done = {}
    try:
        for seed in opts.seeds:
            if labels_path(out, seed).is_file() and str(seed) in seeds_done:
                log(f"seed {seed}: resumed ({seeds_done[str(seed)]['labels']} labels)")
                continue
            episodes = build_episodes(bundle, seed, opts.protocol.episodes_per_seed, opts.protocol.goal_offset)
            with tqdm(total=opts.protocol.budget_steps, desc=f"label seed {seed}", unit="step",
                      disable=not opts.progress) as bar:
                def on_step(done: int, successes: int) -> None:
                    bar.n = done
                    bar.set_postfix(success=f"{successes}/{len(episodes)}", refresh=False)
                    bar.refresh()

                outcome = run_seed(episodes, agent, opts.protocol, bundle.render_size, bundle.with_target, seed,
                                   on_step)
            labels = agent.pop_labels()
            labels.save(labels_path(out, seed))
            successes = sum(tr.success_step is not None for tr in outcome.traces)
            seeds_done[str(seed)] = {"episodes": len(episodes), "successes": successes, "labels": len(labels),
                                     "seconds": round(outcome.wall_seconds, 1)}
            write_json_atomic(config_path, {"setting": setting, "seeds": seeds_done})
            log(f"seed {seed}: {successes}/{len(episodes)} episodes reached their goal, {len(labels)} labels")
    finally:
        agent.close()
    total = sum(s["labels"] for s in seeds_done.values())
    rate = sum(s["successes"] for s in seeds_done.values()) / max(sum(s["episodes"] for s in seeds_done.values()), 1)
    return {"labels": total, "success_rate": rate, "seeds": seeds_done, "seconds": time.perf_counter() - t0}


def first_block_errors(predicted: np.ndarray, labels: TeacherLabels) -> np.ndarray:
    """(n, 2 f) blocks against the labels' first blocks -> (n,) mean squared error per state."""
    return np.square(np.asarray(predicted, dtype=np.float64) - labels.actions[:, 0]).mean(axis=-1)


def policy_first_blocks(policy: Any, labels: TeacherLabels) -> np.ndarray:
    """The policy's first block (n, 2 f) at every labelled state, told what the policy was told."""
    told = torch.as_tensor(labels.blocks_to_goal) if policy.config.horizon_conditioned else None
    with torch.no_grad():
        out = policy(torch.as_tensor(labels.slots), torch.as_tensor(labels.proprio), torch.as_tensor(labels.goal_slots),
                     torch.as_tensor(labels.goal_proprio), told)
    return out[:, 0].numpy()
