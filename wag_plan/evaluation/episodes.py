"""Evaluation episodes: start/goal sampling, the episode bundle that ships with a checkpoint,
and the exact replay of each goal.

The protocol (REFERENCE.md section 3): for seed s, draw ``n`` rows uniformly
without replacement, with ``np.random.default_rng(s)``, over the (episode,
step) rows of the held-out trajectories whose step satisfies
``step <= length - goal_offset - 1`` (``length - 26`` for the 25-step offset);
the goal is the state ``goal_offset`` env steps later IN THE SAME trajectory,
i.e. global row ``start + goal_offset``.

Goals are not read from the recording but replayed: the env is restored to the
recorded start snapshot exactly (``sim_state``) and the recorded ABSOLUTE PD
targets (``action_abs``) are executed in an absolute-mode env, through
``step_target`` (as recorded: 1.2% of the shipped bundle's targets lie outside
the action space ``Box(0, 512)``, where the agent is beyond a wall, and
``step`` would clip them). The collector executes exactly those float32
targets, so this is the recorded trajectory's own input; the relative actions
are derived values (``(target - pos) / 100`` rounded to float32). The replayed goal is therefore exactly reachable from the
start; its deviation from the recorded state (pymunk's cached contact impulses
are not part of a snapshot, and contact-rich pushes amplify that) is measured
and reported.

The bundle (``episodes.npz``) holds only what evaluation needs (sim states,
states and actions of the rows) plus the render settings and the train-split
action statistics, so evaluation needs no dataset.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from envs import PushTEnv
from wag_plan.atomic_io import save_npz_atomic

BUNDLE_FORMAT_VERSION = 1
BUNDLE_KIND = "wag_plan_eval_episodes"
# Whole val trajectories are shipped while they stay below this size; beyond it only the
# windows of the seeds below are kept.
WHOLE_SPLIT_MAX_BYTES = 32 * 2**20
WINDOW_SEEDS: tuple[int, ...] = tuple(range(10))
_ROW_ARRAYS = ("sim_state", "state", "action_rel", "action_abs")


def valid_start_rows(episode_ends: np.ndarray, goal_offset: int) -> np.ndarray:
    """Global rows ``r`` whose goal row ``r + goal_offset`` lies in the same episode.

    episode_ends: (E,) cumulative exclusive ends. Returns (M,) int64, increasing.
    For an episode of length L that is steps 0 .. L - goal_offset - 1.
    """
    ends = np.asarray(episode_ends, dtype=np.int64)
    if ends.ndim != 1 or np.any(np.diff(np.concatenate([[0], ends])) <= 0):
        raise ValueError(f"episode_ends must be strictly increasing positive ends, got {ends[:10]}...")
    begins = np.concatenate([[0], ends[:-1]])
    pieces = [np.arange(b, e - goal_offset, dtype=np.int64) for b, e in zip(begins, ends) if e - b > goal_offset]
    return np.concatenate(pieces) if pieces else np.zeros(0, dtype=np.int64)


def sample_start_rows(episode_ends: np.ndarray, seed: int, n: int, goal_offset: int) -> np.ndarray:
    """The protocol's draw: (n,) start rows, in draw order, distinct, deterministic per seed."""
    rows = valid_start_rows(episode_ends, goal_offset)
    if n > len(rows):
        raise ValueError(f"asked for {n} episodes but the held-out trajectories have only {len(rows)} "
                         f"start rows with a goal {goal_offset} steps ahead")
    rng = np.random.default_rng(seed)
    return rows[rng.choice(len(rows), size=n, replace=False)]


def episode_and_step(episode_ends: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Global rows (n,) -> (episode index (n,), step within the episode (n,))."""
    ends = np.asarray(episode_ends, dtype=np.int64)
    rows = np.asarray(rows, dtype=np.int64)
    episode = np.searchsorted(ends, rows, side="right")
    begins = np.concatenate([[0], ends[:-1]])
    return episode, rows - begins[episode]


@dataclass(frozen=True)
class EpisodeBundle:
    """Rows of held-out trajectories, enough to rebuild every start/goal pair.

    episode_ends: (E,) cumulative exclusive ends of the FULL split (the sampler's domain).
    rows:         (M,) increasing global row ids present below (all rows, or the windows).
    sim_state:    (M, 10) float64 exact snapshots; state: (M, 7) float32;
    action_rel / action_abs: (M, 2) float32 relative actions / absolute PD targets (px).
    meta:         render_size, with_target, action_rel_mean/std (2,), proprio_mean/std (4,), source.
    """

    episode_ends: np.ndarray
    rows: np.ndarray
    sim_state: np.ndarray
    state: np.ndarray
    action_rel: np.ndarray
    action_abs: np.ndarray
    meta: dict[str, Any]

    @property
    def render_size(self) -> int:
        return int(self.meta["render_size"])

    @property
    def with_target(self) -> bool:
        return bool(self.meta.get("with_target", True))

    def _index(self, wanted: np.ndarray) -> np.ndarray:
        idx = np.searchsorted(self.rows, wanted)
        ok = (idx < len(self.rows)) & (self.rows[np.minimum(idx, len(self.rows) - 1)] == wanted)
        if not np.all(ok):
            missing = np.asarray(wanted)[~ok].reshape(-1)[:5].tolist()
            raise ValueError(f"the episode bundle lacks rows {missing}...: it holds only the windows of "
                             f"seeds {self.meta.get('window_seeds')} at up to {self.meta.get('window_episodes')} "
                             "episodes; re-export it from the dataset with the seeds you need")
        return idx

    def window(self, start_rows: np.ndarray, goal_offset: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Start snapshots (n, 10), the recorded absolute targets (n, goal_offset, 2) and the
        recorded goal snapshots (n, 10) of the windows starting at ``start_rows``."""
        start_rows = np.asarray(start_rows, dtype=np.int64)
        steps = start_rows[:, None] + np.arange(goal_offset + 1)[None, :]
        idx = self._index(steps)
        return self.sim_state[idx[:, 0]], self.action_abs[idx[:, :-1]], self.sim_state[idx[:, -1]]


def _dataset_meta(dataset_dir: Path) -> dict[str, Any]:
    meta_path = dataset_dir / "meta.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"{dataset_dir} is not a complete dataset (no meta.json)")
    return json.loads(meta_path.read_text())


def export_bundle(dataset_dir: str | os.PathLike, out_path: str | os.PathLike, *, split: str = "val",
                  goal_offset: int = 25, window_seeds: tuple[int, ...] = WINDOW_SEEDS,
                  window_episodes: int = 50, whole_max_bytes: int = WHOLE_SPLIT_MAX_BYTES) -> dict[str, Any]:
    """Extract the evaluation episodes of ``dataset_dir/split`` into an ``.npz`` (atomically).

    Ships the whole split when it is small (any seed and episode count then
    works); otherwise only the ``goal_offset + 1``-row windows of ``window_seeds``
    at ``window_episodes`` episodes each. Returns the bundle's meta.
    """
    if window_episodes < 1 or not window_seeds:
        raise ValueError(f"export needs window_episodes >= 1 and at least one window seed, got {window_episodes} "
                         f"and {tuple(window_seeds)}")
    dataset_dir = Path(dataset_dir)
    meta = _dataset_meta(dataset_dir)
    split_dir = dataset_dir / split
    arrays = {}
    for name in (*_ROW_ARRAYS, "episode_ends"):
        path = split_dir / f"{name}.npy"
        if not path.is_file():
            raise FileNotFoundError(f"dataset split {split_dir} lacks {name}.npy (see docs/FORMATS.md)")
        arrays[name] = np.load(path, mmap_mode="r")
    n_rows = int(arrays["episode_ends"][-1])
    if any(len(arrays[k]) != n_rows for k in _ROW_ARRAYS):
        raise ValueError(f"{split_dir}: row arrays disagree with episode_ends ({n_rows} rows)")
    bytes_per_row = sum(arrays[k].dtype.itemsize * int(np.prod(arrays[k].shape[1:])) for k in _ROW_ARRAYS)
    if n_rows * bytes_per_row <= whole_max_bytes:
        rows = np.arange(n_rows, dtype=np.int64)
        mode = "whole"
    else:
        starts = np.concatenate([sample_start_rows(arrays["episode_ends"], s, window_episodes, goal_offset)
                                 for s in window_seeds])
        rows = np.unique((starts[:, None] + np.arange(goal_offset + 1)[None, :]).reshape(-1))
        mode = "windows"
    stats = meta.get("stats", {})
    env_meta = meta.get("env", {})
    bundle_meta = {
        "kind": BUNDLE_KIND,
        "format_version": BUNDLE_FORMAT_VERSION,
        "mode": mode,
        "split": split,
        "goal_offset": goal_offset,
        "replay_actions": "action_abs (absolute-mode env)",
        "window_seeds": list(window_seeds) if mode == "windows" else None,
        "window_episodes": window_episodes if mode == "windows" else None,
        "render_size": int(meta.get("render_size", env_meta.get("render_size", 64))),
        "with_target": bool(env_meta.get("with_target", True)),
        "action_rel_mean": stats.get("action_rel_mean"),
        "action_rel_std": stats.get("action_rel_std"),
        "proprio_mean": stats.get("proprio_mean"),
        "proprio_std": stats.get("proprio_std"),
        "source": {"dataset": str(dataset_dir), "policy": meta.get("policy"), "seed": meta.get("seed"),
                   "splits": meta.get("splits")},
    }
    save_npz_atomic(Path(out_path), dict(
        episode_ends=np.asarray(arrays["episode_ends"], dtype=np.int64), rows=rows,
        sim_state=np.asarray(arrays["sim_state"][rows], dtype=np.float64),
        state=np.asarray(arrays["state"][rows], dtype=np.float32),
        action_rel=np.asarray(arrays["action_rel"][rows], dtype=np.float32),
        action_abs=np.asarray(arrays["action_abs"][rows], dtype=np.float32),
        meta=np.frombuffer(json.dumps(bundle_meta).encode(), dtype=np.uint8)), compressed=True)
    return bundle_meta


def load_bundle(path: str | os.PathLike) -> EpisodeBundle:
    """Read an ``episodes.npz`` written by :func:`export_bundle`, with clear errors."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"episode bundle not found: {path} (write it with `wag-plan export-episodes`)")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
        meta = json.loads(bytes(data.pop("meta")).decode())
    except Exception as err:  # truncated or foreign file
        raise ValueError(f"cannot read episode bundle {path}: {err}") from err
    if meta.get("kind") != BUNDLE_KIND or meta.get("format_version") != BUNDLE_FORMAT_VERSION:
        raise ValueError(f"{path} is not a version-{BUNDLE_FORMAT_VERSION} episode bundle (meta: {meta})")
    needed = {"episode_ends", "rows", *_ROW_ARRAYS}
    if needed - set(data):
        raise ValueError(f"episode bundle {path} lacks {sorted(needed - set(data))}")
    m = len(data["rows"])
    if any(len(data[k]) != m for k in _ROW_ARRAYS) or data["sim_state"].shape[1:] != (10,):
        raise ValueError(f"episode bundle {path} has inconsistent array shapes")
    return EpisodeBundle(meta=meta, **{k: data[k] for k in needed})


@dataclass(frozen=True)
class EvalEpisode:
    """One start/goal pair, with its goal replayed in the simulator.

    start_sim / goal_sim: (10,) snapshots; goal_state: (7,) observation state of the goal
    (angle wrapped to [0, 2 pi)); actions_abs: (goal_offset, 2) the recorded absolute targets.
    goal_deviation: max |replayed - recorded| over the goal's positions (px) and angle (rad).
    """

    seed: int
    index: int
    start_row: int
    goal_row: int
    episode: int
    step: int
    start_sim: np.ndarray
    goal_sim: np.ndarray
    goal_state: np.ndarray
    actions_abs: np.ndarray
    goal_deviation: float


# Where the proprio (agent x, y, vx, vy) sits in a 7-d observation state.
PROPRIO_FROM_STATE: tuple[int, ...] = (0, 1, 5, 6)


def observation_state(sim_state: np.ndarray) -> np.ndarray:
    """(…, 10) snapshot -> (…, 7) observation state (angle wrapped), as the env reports it."""
    s = np.asarray(sim_state, dtype=np.float64)
    return np.concatenate([s[..., 0:4], np.mod(s[..., 4:5], 2 * np.pi), s[..., 5:7]], axis=-1)


def replay_goal(env: PushTEnv, start_sim: np.ndarray, actions_abs: np.ndarray) -> np.ndarray:
    """Restore ``start_sim`` exactly, execute the absolute targets (goal_offset, 2) as recorded
    (``step_target``: not clipped into the action space), return the final snapshot (10,)."""
    if env.action_mode != "absolute":
        raise ValueError("goals are replayed with the recorded absolute targets: use an absolute-mode env")
    env.reset(options={"sim_state": start_sim})
    for a in actions_abs:
        env.step_target(np.asarray(a, dtype=np.float64))
    return env.get_state()


def build_episodes(bundle: EpisodeBundle, seed: int, n: int, goal_offset: int) -> list[EvalEpisode]:
    """The ``n`` evaluation episodes of ``seed``: sampled, windowed and goal-replayed."""
    if goal_offset != bundle.meta.get("goal_offset", goal_offset) and bundle.meta.get("mode") == "windows":
        raise ValueError(f"bundle windows are {bundle.meta['goal_offset']} steps long, asked for {goal_offset}")
    starts = sample_start_rows(bundle.episode_ends, seed, n, goal_offset)
    episode, step = episode_and_step(bundle.episode_ends, starts)
    start_sim, actions, recorded_goal = bundle.window(starts, goal_offset)
    env = PushTEnv(obs_type="state", action_mode="absolute", render_size=bundle.render_size,
                   with_target=bundle.with_target)
    out = []
    for i in range(n):
        goal_sim = replay_goal(env, start_sim[i], actions[i])
        deviation = float(np.max(np.abs(goal_sim[:5] - recorded_goal[i, :5])))
        out.append(EvalEpisode(seed=seed, index=i, start_row=int(starts[i]), goal_row=int(starts[i] + goal_offset),
                               episode=int(episode[i]), step=int(step[i]), start_sim=start_sim[i].copy(),
                               goal_sim=goal_sim, goal_state=observation_state(goal_sim),
                               actions_abs=actions[i].copy(), goal_deviation=deviation))
    return out
