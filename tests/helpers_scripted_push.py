"""TEST FIXTURE: scripted-push datasets in the ``docs/FORMATS.md`` layout, for the tests.

Not the training collector (that is ``wag-plan collect``): a small, dependency-free
source of PushT trajectories with purposeful pushes, so that the evaluation
pipeline (start/goal sampling, goal replay, the oracle's ceiling) can be
exercised and measured before an expert dataset exists.

The pusher walks around the block at a safe radius to the side opposite a push
direction, then pushes through the block's centre of gravity for 20-45 steps at
8-20 px per step, with small Gaussian noise; every step moves at most
``max_step_px``.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from envs import PushTEnv
from envs.pusht_env import RELATIVE_ACTION_SCALE
from wag_plan.atomic_io import save_npy_atomic, write_json_atomic

_COG_LOCAL = np.array([0.0, 45.0])  # the T's centre of gravity in its local frame
_ORBIT_RADIUS = 110.0  # clear of the T (max extent from the CoG ~ 83 px) plus the agent's radius


@dataclass(frozen=True)
class ScriptedPushConfig:
    n_train_episodes: int = 4
    n_val_episodes: int = 4
    episode_length: int = 80
    render_size: int = 64
    max_step_px: float = 25.0
    noise_px: float = 2.0
    seed: int = 0


class ScriptedPusher:
    """Orbit to behind the block, push through its centre of gravity, repeat."""

    def __init__(self, rng: np.random.Generator, max_step_px: float, noise_px: float) -> None:
        self.rng, self.max_step, self.noise = rng, max_step_px, noise_px
        self._new_push(np.array([256.0, 256.0]))

    def _new_push(self, cog: np.ndarray) -> None:
        # Bias the direction towards the centre so that pushes rarely end at a wall, and keep
        # the point behind the block inside the frame so the orbit can reach it.
        to_centre = np.array([256.0, 256.0]) - cog
        for _ in range(20):
            d = self.rng.normal(size=2) + 1.5 * to_centre / (np.linalg.norm(to_centre) + 1e-9)
            d /= np.linalg.norm(d)
            behind = cog - _ORBIT_RADIUS * d
            if np.all((behind > 30.0) & (behind < 482.0)):
                break
        self.direction = d
        # A lateral offset of the push line off the centre of gravity makes the block turn.
        self.offset = float(self.rng.uniform(-35.0, 35.0))
        self.push_steps = int(self.rng.integers(20, 46))
        self.speed = float(self.rng.uniform(8.0, 20.0))
        self.orbit_steps = 0
        self.phase = "orbit"

    def target(self, state: np.ndarray) -> np.ndarray:
        """state: (7,) observation state -> (2,) PD target (px)."""
        agent = state[:2].astype(np.float64)
        c, s = math.cos(state[4]), math.sin(state[4])
        cog = state[2:4] + np.array([[c, -s], [s, c]]) @ _COG_LOCAL
        if self.phase == "orbit":
            self.orbit_steps += 1
            if self.orbit_steps > 60:  # stuck (e.g. at a wall): choose another push
                self._new_push(cog)
            perp = np.array([-self.direction[1], self.direction[0]])
            start = -_ORBIT_RADIUS * self.direction + self.offset * perp
            rel = agent - cog
            radius = np.linalg.norm(rel)
            have = math.atan2(rel[1], rel[0])
            want = math.atan2(start[1], start[0])
            diff = (want - have + math.pi) % (2 * math.pi) - math.pi
            if abs(diff) < 0.15 and abs(radius - _ORBIT_RADIUS) < 15:
                self.phase = "push"
            else:
                step_angle = float(np.clip(diff, -self.max_step / _ORBIT_RADIUS, self.max_step / _ORBIT_RADIUS))
                goal = cog + _ORBIT_RADIUS * np.array([math.cos(have + step_angle), math.sin(have + step_angle)])
                return self._limited(agent, goal)
        self.push_steps -= 1
        if self.push_steps <= 0:
            self._new_push(cog)
        goal = agent + self.speed * self.direction
        return self._limited(agent, goal)

    def _limited(self, agent: np.ndarray, goal: np.ndarray) -> np.ndarray:
        goal = goal + self.rng.normal(scale=self.noise, size=2)
        goal = np.clip(goal, 20.0, 492.0)
        delta = goal - agent
        norm = np.linalg.norm(delta)
        if norm > self.max_step:
            delta *= self.max_step / norm
        return agent + delta


def _rollout_episode(env: PushTEnv, pusher: ScriptedPusher, length: int, seed: int) -> dict[str, np.ndarray]:
    obs, _ = env.reset(seed=seed)
    rows: dict[str, list] = {k: [] for k in ("pixels", "state", "proprio", "action_rel", "action_abs", "sim_state")}
    for _ in range(length):
        sim = env.get_state()
        # As the collector: execute exactly the stored float32 absolute target, so that a replay
        # of the stored targets reproduces the trajectory; the relative action is derived.
        target = pusher.target(obs["state"].astype(np.float64)).astype(np.float32)
        rows["pixels"].append(obs["pixels"])
        rows["state"].append(obs["state"])
        rows["proprio"].append(obs["proprio"])
        rows["sim_state"].append(sim)
        rows["action_abs"].append(target)
        rows["action_rel"].append(((target.astype(np.float64) - sim[:2]) / RELATIVE_ACTION_SCALE).astype(np.float32))
        obs, *_ = env.step(target.astype(np.float64))
    return {k: np.stack(v) for k, v in rows.items()}


def write_scripted_dataset(out_dir: str | Path, config: ScriptedPushConfig = ScriptedPushConfig()) -> Path:
    """Collect train and val splits of scripted pushes into ``out_dir`` (FORMATS.md layout)."""
    out = Path(out_dir)
    env = PushTEnv(obs_type="dict", action_mode="absolute", render_size=config.render_size)
    rng = np.random.default_rng(config.seed)
    splits = {"train": config.n_train_episodes, "val": config.n_val_episodes}
    split_meta, stats = {}, {}
    episode_seed = config.seed * 100_003
    for split, n_episodes in splits.items():
        episodes = []
        for _ in range(n_episodes):
            pusher = ScriptedPusher(rng, config.max_step_px, config.noise_px)
            episodes.append(_rollout_episode(env, pusher, config.episode_length, episode_seed))
            episode_seed += 1
        arrays = {k: np.concatenate([e[k] for e in episodes]) for k in episodes[0]}
        arrays["state"] = arrays["state"].astype(np.float32)
        arrays["proprio"] = arrays["proprio"].astype(np.float32)
        arrays["episode_ends"] = np.cumsum([config.episode_length] * n_episodes).astype(np.int64)
        for name, arr in arrays.items():
            save_npy_atomic(out / split / f"{name}.npy", arr)
        split_meta[split] = {"episodes": n_episodes, "steps": int(len(arrays["state"]))}
        if split == "train":
            stats = {
                "action_rel_mean": arrays["action_rel"].mean(0).tolist(),
                "action_rel_std": arrays["action_rel"].std(0).tolist(),
                "proprio_mean": arrays["proprio"].mean(0).tolist(),
                "proprio_std": arrays["proprio"].std(0).tolist(),
            }
    meta = {
        "format_version": 1,
        "render_size": config.render_size,
        "env": {"render_size": config.render_size, "with_target": True},
        "policy": {"name": "scripted-push", **asdict(config)},
        "seed": config.seed,
        "wag_plan_version": "synthetic",
        "splits": split_meta,
        "stats": stats,
    }
    write_json_atomic(out / "meta.json", meta)  # last: marks the dataset complete
    return out


def main() -> None:  # pragma: no cover - manual use: python tests/helpers_scripted_push.py OUT [N_VAL]
    import sys

    out = sys.argv[1]
    n_val = int(sys.argv[2]) if len(sys.argv) > 2 else 20
    cfg = ScriptedPushConfig(n_train_episodes=2, n_val_episodes=n_val, episode_length=150)
    print(json.dumps(str(write_scripted_dataset(out, cfg))))


if __name__ == "__main__":  # pragma: no cover
    main()
