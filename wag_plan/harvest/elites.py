"""The planner's own questions as training data: the elites of every CEM iteration at planning calls
from a dataset's states.

A world model trained on expert pushes is wrong exactly where the planner looks: CEM keeps the
candidates the model thinks best, and those are the sequences it has never seen (issue 30;
``check-exploitation``). ``harvest_elites`` plans, with a checkpoint's model and the published
protocol, from ``calls`` rows of the source dataset's train split (and ``val_calls`` of its val
split) towards the frame ``goal_offset`` steps later, and keeps the ``elites_per_iteration``
cheapest candidates of every iteration and the plan CEM returns (its final mean, which it scores
last): ``iterations * elites_per_iteration + 1`` plans a call. `wag-plan derive --kind elites` then executes them in
the simulator from the same rows, so a retrained model learns what its favourite plans truly do;
the next round plans with the retrained model.

A planning call sees what an evaluation's later calls see: ``history_len`` recorded frames
``frameskip`` apart (the row and the ones before it, with the actions between) and the goal
image. Rows are drawn without replacement from those with ``prefix_steps`` recorded steps before
them (the derived episode's history) and ``goal_offset`` after them, seeded by ``seed`` and the
split alone.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import Tensor

from wag_plan.data.collect import SPLIT_STREAMS
from wag_plan.data.derive import source_fingerprint
from wag_plan.data.format import PushTDataset, Split
from wag_plan.data.plans import PlanSet, SplitPlans
from wag_plan.evaluation.agents.latent import LatentPlanningAgent, clip_to_action_space
from wag_plan.evaluation.config import PlannerConfig, ProtocolConfig, RuntimeConfig
from wag_plan.evaluation.protocol import PlanRequest


@dataclass(frozen=True)
class EliteHarvestConfig:
    """How many planning calls, and what each keeps."""

    calls: int = 400
    val_calls: int = 20
    elites_per_iteration: int = 3
    batch: int = 50  # planning calls planned together
    seed: int = 0
    prefix_steps: int = 15  # recorded steps a derived episode starts with (derive's default)

    def __post_init__(self) -> None:
        if self.calls < 1 or self.val_calls < 0 or self.elites_per_iteration < 1 or self.batch < 1 or self.seed < 0:
            raise ValueError(f"plan-elites needs calls >= 1, val_calls >= 0, elites_per_iteration >= 1, batch >= 1 "
                             f"and seed >= 0; got {asdict(self)}")


class EliteRecorder:
    """Wraps a batched cost ``actions (P, N, H, A) -> (P, N)``; every call (one planner iteration)
    keeps the ``k`` cheapest candidates of each problem."""

    def __init__(self, k: int) -> None:
        self.k = k
        self.kept: list[Tensor] = []

    def wrap(self, cost_fn: Callable[[Tensor], Tensor]) -> Callable[[Tensor], Tensor]:
        def cost(actions: Tensor) -> Tensor:
            values = cost_fn(actions)
            p, n, h, a = actions.shape
            cheapest = values.topk(min(self.k, n), dim=1, largest=False).indices  # (P, k)
            self.kept.append(torch.gather(actions, 1, cheapest[..., None, None].expand(-1, -1, h, a)).cpu())
            return values
        return cost

    def take(self) -> Tensor:
        """(P, calls * k, H, A) every kept candidate since the last take, in call order."""
        out = torch.cat(self.kept, dim=1)
        self.kept = []
        return out


def harvest_rows(split: Split, n: int, seed: int, split_name: str, before: int, after: int) -> np.ndarray:
    """(n,) global rows with ``before`` rows of their episode before them and ``after`` after them, drawn
    without replacement (module doc)."""
    ends = split.episode_ends
    begins = np.concatenate([[0], ends[:-1]])
    eligible = np.concatenate([np.arange(b + before, e - after) for b, e in zip(begins, ends) if e - after > b + before])
    if len(eligible) < n:
        raise ValueError(f"{split.folder} has {len(eligible)} rows with {before} steps before and {after} after "
                         f"them, fewer than the {n} planning calls asked for")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 20, SPLIT_STREAMS[split_name]]))
    return np.sort(rng.choice(eligible, size=n, replace=False))


def request_at(split: Split, rows: np.ndarray, protocol: ProtocolConfig, history_len: int, with_state: bool,
               first_id: int) -> PlanRequest:
    """The planning call at each of ``rows`` (n,): recorded history up to the row, the goal ``goal_offset`` later."""
    f = protocol.frameskip
    hist = rows[:, None] + (np.arange(history_len) - (history_len - 1)) * f  # (n, T_h)
    goal = rows + protocol.goal_offset
    n, size = len(rows), split.pixels.shape[1]
    between = hist[:, :-1, None] + np.arange(f)  # (n, T_h - 1, f)
    return PlanRequest(
        history_pixels=np.asarray(split.pixels[hist.reshape(-1)]).reshape(n, history_len, size, size, 3),
        history_proprio=np.asarray(split.proprio[hist], dtype=np.float32),
        history_actions=np.asarray(split.action_rel[between], dtype=np.float32).reshape(n, history_len - 1, f, 2),
        goal_pixels=np.asarray(split.pixels[goal]), goal_proprio=np.asarray(split.proprio[goal], dtype=np.float32),
        problem_ids=np.arange(first_id, first_id + n, dtype=np.int64),
        steps_left=np.full(n, protocol.budget_steps, dtype=np.int64),
        history_state=np.asarray(split.state[hist], dtype=np.float32) if with_state else None,
        goal_state=np.asarray(split.state[goal], dtype=np.float32) if with_state else None)


def harvest_split(agent: LatentPlanningAgent, split: Split, split_name: str, n: int, cfg: EliteHarvestConfig,
                  protocol: ProtocolConfig, progress: Callable[[int], None] = lambda done: None) -> SplitPlans:
    """The kept elites of ``n`` planning calls on one split (module doc)."""
    model = agent.model
    f, steps = protocol.frameskip, protocol.horizon * protocol.frameskip
    before = max(cfg.prefix_steps, (model.history_len - 1) * f)
    rows = harvest_rows(split, n, cfg.seed, split_name, before, protocol.goal_offset)
    recorder = EliteRecorder(cfg.elites_per_iteration)
    base_cost_fn = agent.cost_fn
    # The agent plans exactly as in evaluation; only its cost is observed on the way.
    agent.cost_fn = lambda *args, **kwargs: recorder.wrap(base_cost_fn(*args, **kwargs))  # type: ignore[method-assign]
    episodes, starts, actions = [], [], []
    episode_begins = np.concatenate([[0], split.episode_ends[:-1]])
    try:
        agent.reset(cfg.seed * len(SPLIT_STREAMS) + SPLIT_STREAMS[split_name])  # no overlap across seeds
        for call, r0 in enumerate(range(0, n, cfg.batch)):
            batch = rows[r0:r0 + cfg.batch]
            agent.plan(request_at(split, batch, protocol, model.history_len, agent.observes_state, r0), call)
            kept = recorder.take()  # (b, M, H, A) z-scored tokens
            raw = model.denormalize_actions(kept).reshape(len(batch), kept.shape[1], steps, 2)
            episode = split.episode_index(batch)
            episodes.append(np.repeat(episode, kept.shape[1]))
            starts.append(np.repeat(batch - episode_begins[episode], kept.shape[1]))
            actions.append(clip_to_action_space(raw.reshape(-1, steps, 2)).astype(np.float32))
            progress(len(batch))
    finally:
        del agent.cost_fn
    return SplitPlans(np.concatenate(episodes), np.concatenate(starts), np.concatenate(actions))


def harvest_elites(checkpoint: Path, data: Path, cfg: EliteHarvestConfig = EliteHarvestConfig(), model: str = "wag",
                   planner_config: PlannerConfig | None = None, device: str = "cpu",
                   progress: Callable[[int], None] = lambda done: None) -> PlanSet:
    """Plan with ``checkpoint``'s ``model`` from ``data``'s states and return the kept elites (module doc)."""
    from wag_plan.evaluation.agents.build import build_agent
    from wag_plan.evaluation.episodes import load_bundle
    from wag_plan.evaluation.options import EvaluateOptions

    start = time.time()
    protocol = ProtocolConfig()
    opts = EvaluateOptions(seeds=(cfg.seed,), checkpoint=checkpoint, protocol=protocol, planner_config=planner_config,
                           runtime=RuntimeConfig(device=device), model=model)
    bundle = load_bundle(Path(checkpoint) / "episodes.npz")
    agent, header, _ = build_agent(opts, bundle)
    if not isinstance(agent, LatentPlanningAgent) or agent.planner_factory is None:
        raise ValueError(f"plan-elites needs a learned world model and a planner, not --model {model}")
    ds = PushTDataset(data)
    if ds.render_size != bundle.render_size:
        raise ValueError(f"{data} is rendered at {ds.render_size} px, the checkpoint's episodes at another size")
    splits = {"train": harvest_split(agent, ds["train"], "train", cfg.calls, cfg, protocol, progress)}
    if cfg.val_calls:
        splits["val"] = harvest_split(agent, ds["val"], "val", cfg.val_calls, cfg, protocol, progress)
    meta: dict[str, Any] = {"source": str(data), "source_fingerprint": source_fingerprint(data),
                            "checkpoint": str(checkpoint), "model": model,
                            "planner_budget": header.get("planner_budget"), "config": asdict(cfg),
                            "goal_offset": protocol.goal_offset, "wall_s": round(time.time() - start, 1)}
    return PlanSet(splits, meta)
