"""`wag-plan derive`: episodes that start from a dataset's states and take the actions a planner asks about.

The world model is asked about action sequences the expert never takes: CEM samples
white-noise blocks (N(0, 1) in z-scored units at every step, narrowing towards its elites),
and a model trained on smooth, purposeful expert pushes answers those questions wrongly
(docs/EXPERIMENTS.md, issue 30). A derived episode restores an exact simulator snapshot
from a source dataset's split and runs only physics (no expert), so thousands of episodes
cost minutes:

- ``planner``: the source's recorded targets for ``prefix_steps`` (so windows begin with expert
  history, as at a planning call; the restored world follows the source's path to within the
  solver's warm start, see ``restored_env``), then blocks of
  ``frameskip`` steps drawn the way CEM's iterations draw them. Each block has a mean
  ``mu + sqrt(1 - w^2) sigma z`` and per-step noise ``w sigma eps`` (z, eps ~ N(0, 1); mu and
  sigma the data's action mean and std, w drawn per block from ``block_widths``): every step
  is marginally N(mu, sigma^2) like CEM's first iteration, and the steps of a block are
  correlated by 1 - w^2 like the elites of a converged one.
- ``replay``: the source's relative actions replayed with per-step Gaussian noise of std
  ``level * sigma`` (``level`` drawn per episode from ``noise_levels``), as the peers'
  noisy replays of demonstrations.
- ``elites``: the plans of a plan set (``plans``, wag_plan/data/plans.py; `wag-plan plan-elites`
  keeps the cheapest candidates of every CEM iteration at planning calls from the source's
  states): the source's ``prefix_steps`` recorded steps before the planning call's row, then
  the plan's actions. Episode ``i`` of a split is that split's plan ``i``.

Every derived episode is a real trajectory of our simulator (re-simulated from its first row,
it reproduces bit for bit) in the format of
docs/FORMATS.md, with its pixels rendered on read from ``sim_state`` (``"pixels":
"rendered"``); train episodes derive only from the source's train split and val episodes
from its val split, so no training window starts from a held-out (evaluation) state.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from envs import PushTEnv
from envs.pusht_env import RELATIVE_ACTION_HIGH, RELATIVE_ACTION_LOW, RELATIVE_ACTION_SCALE
from wag_plan.data.collect import SPLIT_STREAMS, empty_rows, record_step, write_chunked
from wag_plan.data.format import PushTDataset, Split
from wag_plan.data.plans import PlanSet, SplitPlans

DERIVE_KINDS = ("planner", "replay", "elites")
# The row after an elites plan, which holds the frame the plan ends in (elites_config).
ELITES_HOLD_STEPS = 1
KIND_STREAMS = {"planner": 10, "replay": 11, "elites": 12}  # SeedSequence streams, apart from collect's


@dataclass(frozen=True)
class DeriveConfig:
    """What `wag-plan derive` makes from a source dataset (``source``: its directory). ``plans``: the
    plan set the ``elites`` kind executes (its episode counts and lengths follow from it,
    ``elites_config``)."""

    source: str
    kind: str = "planner"
    episodes: int = 4000
    val_episodes: int = 200
    episode_steps: int = 100
    seed: int = 0
    chunk_episodes: int = 50
    render_size: int = 64  # the source's; set by `derive` from its meta.json
    frameskip: int = 5
    prefix_steps: int = 15  # planner: the source's own steps first (3 blocks of history)
    block_widths: tuple[float, ...] = (0.25, 0.5, 1.0)  # planner: per-step std within a block, x sigma
    noise_levels: tuple[float, ...] = (0.25, 0.5, 1.0)  # replay: per-step noise std, x sigma
    plans: str | None = None  # elites: the plan set file

    def __post_init__(self) -> None:
        if self.kind not in DERIVE_KINDS:
            raise ValueError(f"derive kind must be one of {DERIVE_KINDS}, got {self.kind!r}")
        if self.episodes < 1 or self.val_episodes < 0 or self.chunk_episodes < 1 or self.seed < 0:
            raise ValueError(f"derive needs episodes >= 1, val_episodes >= 0, chunk_episodes >= 1 and seed >= 0; "
                             f"got {self.episodes}, {self.val_episodes}, {self.chunk_episodes}, {self.seed}")
        if self.episode_steps < 2 or self.frameskip < 1 or not 0 <= self.prefix_steps < self.episode_steps:
            raise ValueError(f"derive needs episode_steps >= 2, frameskip >= 1 and 0 <= prefix_steps < "
                             f"episode_steps; got {self.episode_steps}, {self.frameskip}, {self.prefix_steps}")
        if not self.block_widths or any(not 0 < w <= 1 for w in self.block_widths):
            raise ValueError(f"block_widths must be fractions in (0, 1], got {self.block_widths}")
        if not self.noise_levels or any(v < 0 for v in self.noise_levels):
            raise ValueError(f"noise_levels must be >= 0, got {self.noise_levels}")
        if (self.kind == "elites") != (self.plans is not None):
            raise ValueError("derive --kind elites needs --plans FILE (`wag-plan plan-elites`), and only it takes one")

    def to_json(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))


_SOURCES: dict[tuple[str, str], tuple[Split, np.ndarray, np.ndarray]] = {}


def _source(cfg: DeriveConfig, split: str) -> tuple[Split, np.ndarray, np.ndarray]:
    """The source split (memory-mapped, opened once per process) and its action mean and std (2,)."""
    key = (cfg.source, split)
    if key not in _SOURCES:
        ds = PushTDataset(cfg.source)
        stats = ds.stats
        _SOURCES[key] = (ds[split], np.asarray(stats["action_rel_mean"]), np.asarray(stats["action_rel_std"]))
    return _SOURCES[key]


_PLAN_SETS: dict[str, PlanSet] = {}


def _plans(cfg: DeriveConfig) -> PlanSet:
    """The elites kind's plan set, read once per process."""
    assert cfg.plans is not None
    if cfg.plans not in _PLAN_SETS:
        _PLAN_SETS[cfg.plans] = PlanSet.load(cfg.plans)
    return _PLAN_SETS[cfg.plans]


def elites_config(cfg: DeriveConfig) -> DeriveConfig:
    """``cfg`` with the episode counts and length of its plan set: one episode per plan, the
    source's ``prefix_steps`` steps, the plan's, then one hold step. Rows record the frame before
    their action, so without that last row the frame the plan ends in, the one the planner's
    cost scores, would never be a training target."""
    plans = PlanSet.load(cfg.plans)
    counts = {name: len(plans.splits.get(name, SplitPlans.empty(plans.steps))) for name in ("train", "val")}
    if counts["train"] == 0:
        raise ValueError(f"{cfg.plans} holds no train plans")
    return dataclasses.replace(cfg, episodes=counts["train"], val_episodes=counts["val"],
                               episode_steps=cfg.prefix_steps + plans.steps + ELITES_HOLD_STEPS)


def derive_origin(cfg: DeriveConfig, split: str, index: int) -> tuple[int, int, np.random.Generator]:
    """Where derived episode ``index`` starts: (source episode, row within it) and the generator that
    goes on to draw its actions. Seeded from ``(seed, kind, split, index)`` alone."""
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, KIND_STREAMS[cfg.kind], SPLIT_STREAMS[split],
                                                        index]))
    if cfg.kind == "elites":
        plans = _plans(cfg).splits[split]
        return int(plans.episode[index]), int(plans.row[index]) - cfg.prefix_steps, rng
    source = _source(cfg, split)[0]
    need = cfg.prefix_steps if cfg.kind == "planner" else cfg.episode_steps
    lengths = np.diff(np.concatenate([[0], source.episode_ends]))
    eligible = np.flatnonzero(lengths > need)
    if len(eligible) == 0:
        raise ValueError(f"no episode of {source.folder} is longer than {need} steps; derive shorter episodes")
    episode = int(rng.choice(eligible))
    return episode, int(rng.integers(0, lengths[episode] - need)), rng


def restored_env(sim_state: np.ndarray, render_size: int) -> tuple[PushTEnv, np.ndarray]:
    """A fresh absolute-mode env restored to a (10,) snapshot, and its (7,) state observation.

    Replaying an episode's recorded targets from a restore made this way reproduces the episode
    bit for bit. A restore does not reproduce the source's own continuation exactly: the
    source's world had cached contact impulses (and the expert's trial pushes) that a fresh
    world lacks (envs.PushTEnv, "Two ways to place the world"); both are real trajectories of
    the simulator.
    """
    env = PushTEnv(obs_type="state", action_mode="absolute", render_size=render_size)
    obs, _ = env.reset(options={"sim_state": np.asarray(sim_state, dtype=np.float64)})
    return env, obs


def derive_episode(cfg: DeriveConfig, split: str, index: int) -> dict[str, np.ndarray]:
    """One derived episode: per-row arrays (episode_steps, ...) named as in docs/FORMATS.md (no pixels,
    no target pose)."""
    source, mu, sigma = _source(cfg, split)
    episode, offset, rng = derive_origin(cfg, split, index)
    t0 = source.episode_bounds(episode)[0] + offset
    env, obs = restored_env(source.sim_state[t0], cfg.render_size)
    rows = empty_rows(cfg.episode_steps, cfg.render_size, pixels=False, target_pose=False)
    level = float(rng.choice(cfg.noise_levels))
    block_mean = mu
    width = 1.0
    plan = _plans(cfg).splits[split].actions[index] if cfg.kind == "elites" else None
    for t in range(cfg.episode_steps):
        sim = env.get_state()
        if cfg.kind in ("planner", "elites") and t < cfg.prefix_steps:
            action = np.asarray(source.action_abs[t0 + t], dtype=np.float32)  # the source's recorded target
        else:
            if plan is not None:  # the plan, then a hold (relative 0) for the row of its last frame
                step = t - cfg.prefix_steps
                rel = np.asarray(plan[step], dtype=np.float64) if step < len(plan) else np.zeros(2)
            elif cfg.kind == "planner":
                if (t - cfg.prefix_steps) % cfg.frameskip == 0:
                    width = float(rng.choice(cfg.block_widths))
                    block_mean = mu + np.sqrt(1.0 - width ** 2) * sigma * rng.standard_normal(2)
                rel = block_mean + width * sigma * rng.standard_normal(2)
            else:
                rel = np.asarray(source.action_rel[t0 + t], dtype=np.float64) + level * sigma * rng.standard_normal(2)
            rel = np.clip(rel, RELATIVE_ACTION_LOW, RELATIVE_ACTION_HIGH)  # the env's action space
            action = (sim[:2] + RELATIVE_ACTION_SCALE * rel).astype(np.float32)
        obs = record_step(rows, t, env, obs, sim, action, None)
    return rows


def source_fingerprint(source: str | os.PathLike) -> str:
    """sha256 (16 hex) of the source dataset's meta.json: a resumed derive must read the same source."""
    return _file_sha256(Path(source) / "meta.json")


def derive(cfg: DeriveConfig, out: str | os.PathLike, workers: int = 1, resume: bool = False,
           progress: bool = True, max_chunks: int | None = None) -> dict[str, Any] | None:
    """Write ``cfg.kind`` episodes derived from ``cfg.source`` into ``out``; returns the meta, or None when
    stopped after ``max_chunks`` chunks. The source's render size is used (``cfg.render_size`` is
    checked against it)."""
    ds = PushTDataset(cfg.source)
    if Path(out).resolve() == ds.root.resolve():
        raise ValueError(f"--out {out} is the source dataset itself; choose another directory")
    if cfg.render_size != ds.render_size:
        raise ValueError(f"the source {cfg.source} is rendered at {ds.render_size} px, the config says "
                         f"{cfg.render_size} px; derive at the source's size")
    for split, total in (("train", cfg.episodes), ("val", cfg.val_episodes)):
        if total and split not in ds.split_names:
            raise ValueError(f"{cfg.source} has no {split} split to derive {total} episodes from")
    if cfg.kind == "elites":
        _check_plans(cfg, ds)
    policy = {"name": f"derived_{cfg.kind}", "config": cfg.to_json(),
              "source_policy": ds.meta.get("policy", {}).get("name")}
    return write_chunked(cfg, derive_episode, out, policy, workers=workers, resume=resume, progress=progress,
                         max_chunks=max_chunks, rendered_pixels=True, desc=f"derive {cfg.kind}",
                         settings_extra={"source_fingerprint": source_fingerprint(cfg.source),
                                         # a plan set rewritten at the same path must not join a resumed derive
                                         **({"plans_sha256": _file_sha256(cfg.plans)} if cfg.plans else {})})


def _file_sha256(path: str | os.PathLike) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def _check_plans(cfg: DeriveConfig, ds: PushTDataset) -> None:
    """Refuse a plan set made on another source, or whose plans do not fit the config or the source's episodes."""
    plans = PlanSet.load(cfg.plans)
    made_on = plans.meta.get("source_fingerprint")
    if made_on != source_fingerprint(cfg.source):
        raise ValueError(f"{cfg.plans} was planned on a dataset with meta.json fingerprint {made_on}, not on "
                         f"{cfg.source} ({source_fingerprint(cfg.source)}); plan again on this source")
    if cfg.episode_steps != cfg.prefix_steps + plans.steps + ELITES_HOLD_STEPS:
        raise ValueError(f"elites episodes are {cfg.prefix_steps} prefix + {plans.steps} plan + "
                         f"{ELITES_HOLD_STEPS} hold steps, but the config says {cfg.episode_steps}; build the "
                         "config with elites_config")
    for split, wanted in (("train", cfg.episodes), ("val", cfg.val_episodes)):
        split_plans = plans.splits.get(split, SplitPlans.empty(plans.steps))
        if len(split_plans) != wanted:
            raise ValueError(f"{cfg.plans} holds {len(split_plans)} {split} plans, the config asks for {wanted}")
        if not wanted:
            continue
        lengths = np.diff(np.concatenate([[0], ds[split].episode_ends]))
        episode, start = split_plans.episode, split_plans.row - cfg.prefix_steps
        if episode.min() < 0 or episode.max() >= len(lengths) or start.min() < 0 or \
                np.any(split_plans.row >= lengths[episode]):
            raise ValueError(f"{cfg.plans}: some {split} plans start outside the source's episodes or with fewer "
                             f"than {cfg.prefix_steps} recorded steps before them")
        if np.any(np.abs(split_plans.actions) > 1.0 + 1e-6):
            raise ValueError(f"{cfg.plans}: {split} actions outside the env's relative action space [-1, 1]")
