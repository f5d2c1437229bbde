"""Turn executed episodes (a start snapshot and the actions a planner chose) into a dataset.

This is the data-aggregation half of training a world model against its planner: the
planner exploits the model where the expert data never went (README, Planners), so the
episodes it actually executes, replayed here in the simulator, become training windows
(`wag-plan train --extra-data`). Each episode is replayed from its exact start snapshot
in a fresh relative-mode env and recorded row by row like `wag-plan collect` does
(docs/FORMATS.md), so pixels, proprio and actions agree with each other by construction.

An episode of T executed actions gives T + 1 rows: its last frame is kept (a window may
end on it) and, since no action was taken from it, carries a zero action that no window
reads (a window's action blocks stop one row before its last frame).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from envs import PushTEnv
from envs.pusht_env import RELATIVE_ACTION_HIGH, RELATIVE_ACTION_LOW, RELATIVE_ACTION_SCALE
from wag_plan.atomic_io import save_npz_atomic
from wag_plan.data.collect import build_meta, empty_rows, record_frame
from wag_plan.data.format import PARTIAL_DIR, write_meta, write_split


@dataclass(frozen=True)
class ExecutedEpisode:
    """start_sim: (10,) env snapshot; actions_rel: (T, 2) executed relative actions;
    goal_state: (7,) the episode's goal (recorded as the rows' target pose)."""

    start_sim: np.ndarray
    actions_rel: np.ndarray
    goal_state: np.ndarray

    def __post_init__(self) -> None:
        if np.shape(self.start_sim) != (10,) or np.shape(self.goal_state) != (7,):
            raise ValueError(f"start_sim must be (10,) and goal_state (7,), got {np.shape(self.start_sim)} and "
                             f"{np.shape(self.goal_state)}")
        if np.ndim(self.actions_rel) != 2 or np.shape(self.actions_rel)[1] != 2:
            raise ValueError(f"actions_rel must be (T, 2), got {np.shape(self.actions_rel)}")


def _chunk_path(out: Path, seed: int) -> Path:
    return out / PARTIAL_DIR / f"seed_{seed}.npz"


def save_seed_episodes(out: str | os.PathLike, seed: int, episodes: Sequence[ExecutedEpisode]) -> None:
    """Keep one evaluated seed's episodes in ``out/.partial/`` until the dataset is written, so an
    interrupted evaluation that resumes its finished seeds still records them."""
    if not episodes:
        raise ValueError(f"seed {seed}: no episodes to record")
    save_npz_atomic(_chunk_path(Path(out), seed), dict(
        start_sim=np.stack([e.start_sim for e in episodes]).astype(np.float64),
        goal_state=np.stack([e.goal_state for e in episodes]).astype(np.float32),
        lengths=np.asarray([len(e.actions_rel) for e in episodes], dtype=np.int64),
        actions_rel=np.concatenate([np.asarray(e.actions_rel, np.float32).reshape(-1, 2) for e in episodes])))


def has_seed_episodes(out: str | os.PathLike, seed: int) -> bool:
    return _chunk_path(Path(out), seed).is_file()


def load_seed_episodes(out: str | os.PathLike, seed: int) -> list[ExecutedEpisode]:
    path = _chunk_path(Path(out), seed)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: seed {seed} was not recorded")
    with np.load(path) as z:
        bounds = np.concatenate([[0], np.cumsum(z["lengths"])])
        return [ExecutedEpisode(z["start_sim"][i], z["actions_rel"][bounds[i]:bounds[i + 1]], z["goal_state"][i])
                for i in range(len(z["lengths"]))]


def replay_rows(episode: ExecutedEpisode, render_size: int) -> dict[str, np.ndarray]:
    """The episode's per-row arrays (T + 1, ...) named as in docs/FORMATS.md.

    The actions are clipped into the env's space ``Box(-1, 1)`` first, as the env executes them:
    the evaluation records executed actions, which are inside it, but a recording made before the
    env clipped may hold actions outside it, and the rows must say what moved the world.
    """
    env = PushTEnv(obs_type="state", action_mode="relative", render_size=render_size)
    obs, _ = env.reset(options={"sim_state": np.asarray(episode.start_sim, dtype=np.float64)})
    actions = np.clip(np.asarray(episode.actions_rel, dtype=np.float32), RELATIVE_ACTION_LOW, RELATIVE_ACTION_HIGH)
    n = len(actions) + 1
    rows = empty_rows(n, render_size)
    target = np.asarray(episode.goal_state, dtype=np.float32)[2:5]
    for t in range(n):
        sim = env.get_state()
        action = actions[t] if t < len(actions) else np.zeros(2, np.float32)
        record_frame(rows, t, env, obs, sim, target)
        rows["action_rel"][t] = action
        # The PD target the relative step aims at, as an absolute-mode env would be given it.
        rows["action_abs"][t] = sim[:2] + RELATIVE_ACTION_SCALE * action.astype(np.float64)
        if t < len(actions):
            obs, _, _, _, info = env.step(action.astype(np.float64))
            rows["contacts"][t] = info["n_contacts"]
        else:
            rows["contacts"][t] = 0
    return rows


def check_record_target(out: str | os.PathLike) -> None:
    """Refuse a directory that already holds a finished dataset (checked before planning starts, too)."""
    if (Path(out) / "meta.json").exists():
        raise ValueError(f"{out} already holds a dataset; choose another --record directory or delete it")


def record_dataset(episodes: Sequence[ExecutedEpisode], out: str | os.PathLike, render_size: int,
                   source: dict[str, Any], val_every: int = 10) -> dict[str, Any]:
    """Write ``episodes`` as a dataset in ``out``: every ``val_every``-th one (0, 10, ...) to the
    val split, the rest to train; ``source`` (what planned them) goes into meta.json. Returns the meta."""
    out = Path(out)
    check_record_target(out)
    if val_every < 2:
        raise ValueError(f"val_every must be >= 2 (one episode in val_every goes to val), got {val_every}")
    by_split: dict[str, list[ExecutedEpisode]] = {"train": [], "val": []}
    for i, episode in enumerate(episodes):
        by_split["val" if i % val_every == 0 else "train"].append(episode)
    empty = [name for name, eps in by_split.items() if not eps]
    if empty:
        raise ValueError(f"{len(episodes)} episodes leave the {' and '.join(empty)} split empty; record at least "
                         f"2 (the first of every {val_every} goes to val, the others to train)")
    splits = {}
    for name, eps in by_split.items():
        steps = sum(len(e.actions_rel) + 1 for e in eps)
        write_split(out / name, (replay_rows(e, render_size) for e in eps), steps, render_size)
        splits[name] = {"episodes": len(eps), "steps": steps}
    meta = build_meta(render_size, {"kind": "executed plans", **source}, int(source.get("seed", 0)), splits, out,
                      extra={"final_row_action": "zero: no action is taken from an episode's last frame, and no "
                                                 "window reads it"})
    write_meta(out, meta)
    partial = out / PARTIAL_DIR  # the per-seed episodes of save_seed_episodes, now in the dataset
    if partial.is_dir():
        shutil.rmtree(partial)
    return meta
