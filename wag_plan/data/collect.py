"""`wag-plan collect`: expert episodes in the dataset format, resumable and worker-count independent.

Each episode is seeded from ``(seed, split, index)`` alone, and episodes are
grouped into chunks that are saved as they finish under ``OUT/.partial/``; so a
dataset is the same bit for bit whatever the worker count, and an interrupted
collect resumes where it stopped. The final split arrays and ``meta.json``
(last) are written once every chunk is done.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import wag_plan
from envs import ENV_ID, REFERENCE_EXACT, PushTEnv
from envs.geometry import SUCCESS_ANGLE_RAD, SUCCESS_POS_PX, angle_distance
from wag_plan.atomic_io import require_free_space, save_npz_atomic, write_json_atomic
from wag_plan.data.format import FORMAT_VERSION, PARTIAL_DIR, PIXELS_RENDERED, row_bytes, write_meta, write_split
from wag_plan.expert import COLLECT_EXPERT, ExpertConfig, PushExpert, random_target_pose

SPLIT_STREAMS = {"train": 0, "val": 1}  # SeedSequence stream per split (2 is expert-eval's)


@dataclass(frozen=True)
class CollectConfig:
    """What `wag-plan collect` produces by default: 2000 train + 150 val episodes of 200 steps at 64 px."""

    episodes: int = 2000
    val_episodes: int = 150
    episode_steps: int = 200
    render_size: int = 64
    seed: int = 0
    chunk_episodes: int = 10
    goal_zone_prob: float = 0.5  # chance that a new expert target is the env's fixed goal zone
    expert: ExpertConfig = field(default_factory=lambda: COLLECT_EXPERT)
    # False: no pixels.npy; readers draw the frames from sim_state (the renderer is deterministic and
    # fast), so 20,000 episodes take ~1 GB instead of ~100 GB. True: the frames are written too.
    store_pixels: bool = False

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.val_episodes < 0 or self.episode_steps < 2 or self.chunk_episodes < 1:
            raise ValueError(f"collect needs episodes >= 1, val_episodes >= 0, episode_steps >= 2 and "
                             f"chunk_episodes >= 1; got {self.episodes}, {self.val_episodes}, "
                             f"{self.episode_steps}, {self.chunk_episodes}")
        # Checked here, before .partial/config.json is written: a bad value found by the first
        # chunk would leave a folder that neither a fresh collect nor --resume accepts.
        if self.render_size < 8 or self.seed < 0 or not 0.0 <= self.goal_zone_prob <= 1.0:
            raise ValueError(f"collect needs render_size >= 8 px, seed >= 0 and goal_zone_prob in [0, 1]; got "
                             f"{self.render_size}, {self.seed}, {self.goal_zone_prob}")

    def to_json(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))


def empty_rows(n: int, render_size: int, pixels: bool = True, target_pose: bool = True) -> dict[str, np.ndarray]:
    """Uninitialised per-row arrays of one episode, named and typed as in docs/FORMATS.md.

    ``pixels`` False: no frames (a dataset whose pixels are rendered on read); ``target_pose``
    False: no expert target (derived episodes have none).
    """
    rows = {
        "state": np.empty((n, 7), np.float32), "proprio": np.empty((n, 4), np.float32),
        "action_rel": np.empty((n, 2), np.float32), "action_abs": np.empty((n, 2), np.float32),
        "sim_state": np.empty((n, 10), np.float64), "contacts": np.empty(n, np.int16),
    }
    if pixels:
        rows["pixels"] = np.empty((n, render_size, render_size, 3), np.uint8)
    if target_pose:
        rows["target_pose"] = np.empty((n, 3), np.float32)
    return rows


def record_frame(rows: dict[str, np.ndarray], t: int, env: PushTEnv, obs: np.ndarray, sim: np.ndarray,
                 target: np.ndarray | None) -> None:
    """Fill row ``t``'s frame columns: pixels, state, proprio, sim_state and the target pose
    (the first and the last only where ``rows`` has them).

    obs: (7,) state observation; sim: (10,) ``env.get_state()``; target: (3,) block pose.
    """
    if "pixels" in rows:
        rows["pixels"][t] = env.render_state(sim)
    rows["state"][t] = obs
    rows["proprio"][t] = obs[[0, 1, 5, 6]]
    rows["sim_state"][t] = sim
    if "target_pose" in rows:
        rows["target_pose"][t] = target


def record_step(rows: dict[str, np.ndarray], t: int, env: PushTEnv, obs: np.ndarray, sim: np.ndarray,
                action: np.ndarray, target: np.ndarray | None) -> np.ndarray:
    """Fill row ``t`` (the frame before the action, the action, the target pose), take the
    absolute-mode step, record its contacts; returns the next observation.

    obs: (7,) state observation; sim: (10,) ``env.get_state()``; action: (2,) float32 px target,
    executed as given (``step_target``): the expert follows the agent out through the walls, so
    its targets may leave the action space ``Box(0, 512)``, which ``step`` would clip (the
    relative actions stay within the 25 px pace, well inside ``Box(-1, 1)``).
    """
    record_frame(rows, t, env, obs, sim, target)
    rows["action_abs"][t] = action
    rows["action_rel"][t] = (action.astype(np.float64) - sim[:2]) / 100.0
    obs, _, _, _, info = env.step_target(action.astype(np.float64))
    rows["contacts"][t] = info["n_contacts"]
    return obs


def run_episode(cfg: CollectConfig, split: str, index: int) -> dict[str, np.ndarray]:
    """One expert episode: per-row arrays (episode_steps, ...) named as in docs/FORMATS.md.

    The expert pursues a random target pose and draws a new one whenever the
    block reaches it, so every episode keeps pushing for its whole length.
    """
    env_seq, expert_seq = np.random.SeedSequence([cfg.seed, SPLIT_STREAMS[split], index]).spawn(2)
    rng = np.random.default_rng(expert_seq)
    env = PushTEnv(obs_type="state", action_mode="absolute", render_size=cfg.render_size)
    obs, _ = env.reset(seed=int(env_seq.generate_state(1)[0]))
    expert = PushExpert(cfg.expert, rng)
    target = random_target_pose(rng, cfg.goal_zone_prob)
    expert.reset(target)
    rows = empty_rows(cfg.episode_steps, cfg.render_size, pixels=cfg.store_pixels)
    for t in range(cfg.episode_steps):
        sim = env.get_state()
        block = sim[2:5]
        if np.hypot(*(block[:2] - target[:2])) < SUCCESS_POS_PX and angle_distance(block[2], target[2]) \
                < SUCCESS_ANGLE_RAD:
            target = random_target_pose(rng, cfg.goal_zone_prob)
            expert.reset(target)
        action = expert.act(sim)  # float32 absolute target: replaying the stored value is exact
        obs = record_step(rows, t, env, obs, sim, action, target)
    return rows


def _chunks(cfg: CollectConfig) -> list[tuple[str, int, int]]:
    """(split, first episode index, episode count) of every chunk, in dataset order."""
    out = []
    for split, total in (("train", cfg.episodes), ("val", cfg.val_episodes)):
        out += [(split, first, min(cfg.chunk_episodes, total - first)) for first in range(0, total, cfg.chunk_episodes)]
    return out


def _chunk_path(partial: Path, split: str, first: int) -> Path:
    return partial / f"{split}_{first:06d}.npz"


def _run_chunk(job: tuple[Any, Callable[[Any, str, int], dict[str, np.ndarray]], str, int, int, str]) -> int:
    """Make one chunk of episodes and save it atomically; returns its step count."""
    cfg, make_episode, split, first, count, partial = job
    episodes = [make_episode(cfg, split, first + i) for i in range(count)]
    arrays = {k: np.concatenate([e[k] for e in episodes]) for k in episodes[0]}
    save_npz_atomic(_chunk_path(Path(partial), split, first), arrays)
    return count * cfg.episode_steps


def _iter_episodes(partial: Path, chunks: list[tuple[str, int, int]], steps: int):
    for split, first, count in chunks:
        with np.load(_chunk_path(partial, split, first)) as z:
            arrays = {k: z[k] for k in z.files}
        for i in range(count):
            yield {k: v[i * steps:(i + 1) * steps] for k, v in arrays.items()}


def build_meta(render_size: int, policy: dict[str, Any], seed: int, splits: dict[str, dict[str, int]],
               root: str | os.PathLike, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """meta.json content, with normalisation statistics computed on ``root/train``'s arrays."""
    train = Path(root) / "train"
    action = np.load(train / "action_rel.npy", mmap_mode="r").astype(np.float64)
    proprio = np.load(train / "proprio.npy", mmap_mode="r").astype(np.float64)
    import pymunk

    return {
        "format_version": FORMAT_VERSION,
        "render_size": render_size,
        "env": {"id": ENV_ID, "action_mode": "absolute", "render_size": render_size, "with_target": True,
                "pymunk": pymunk.version, "reference_exact": REFERENCE_EXACT},
        "policy": policy,
        "seed": seed,
        "wag_plan_version": wag_plan.__version__,
        "splits": splits,
        "stats": {"action_rel_mean": action.mean(0).tolist(), "action_rel_std": action.std(0).tolist(),
                  "proprio_mean": proprio.mean(0).tolist(), "proprio_std": proprio.std(0).tolist()},
        **(extra or {}),
    }


def _made_by() -> dict[str, Any]:
    import pymunk

    return {"wag_plan": wag_plan.__version__, "pymunk": pymunk.version, "reference_exact": REFERENCE_EXACT}


def collect(cfg: CollectConfig, out: str | os.PathLike, workers: int = 1, resume: bool = False,
            progress: bool = True, max_chunks: int | None = None) -> dict[str, Any] | None:
    """Collect the dataset into ``out``; returns its meta, or None when stopped after ``max_chunks`` chunks.

    ``resume``: continue the interrupted collect in ``out`` (its settings must match ``cfg``).
    """
    policy = {"name": "push_expert", "config": cfg.to_json()["expert"], "goal_zone_prob": cfg.goal_zone_prob}
    return write_chunked(cfg, run_episode, out, policy, workers=workers, resume=resume, progress=progress,
                         max_chunks=max_chunks, rendered_pixels=not cfg.store_pixels)


def write_chunked(cfg: Any, make_episode: Callable[[Any, str, int], dict[str, np.ndarray]],
                  out: str | os.PathLike, policy: dict[str, Any], *, workers: int = 1, resume: bool = False,
                  progress: bool = True, max_chunks: int | None = None, rendered_pixels: bool = False,
                  desc: str = "collect", settings_extra: dict[str, Any] | None = None) -> dict[str, Any] | None:
    """Make a dataset of ``make_episode(cfg, split, index)`` episodes in resumable chunks.

    cfg: a frozen config with ``episodes``, ``val_episodes``, ``episode_steps``, ``chunk_episodes``,
    ``render_size``, ``seed`` and ``to_json()``; ``make_episode`` a module-level function (workers
    are spawned processes) returning (episode_steps, ...) rows. ``settings_extra``: more that a
    resume must share (e.g. the source dataset's fingerprint). Returns the meta, or None when
    stopped after ``max_chunks`` chunks.
    """
    out = Path(out)
    partial = out / PARTIAL_DIR
    # What a resumed collect must share with the interrupted one: its settings, and the code and
    # physics that made its chunks (pymunk releases drift; see envs).
    config = cfg.to_json()
    settings = {**config, "made_by": _made_by(), **(settings_extra or {})}
    if (out / "meta.json").exists():
        meta = json.loads((out / "meta.json").read_text())
        if resume and partial.exists() and meta.get("collect") == config:
            # Killed after meta.json (written last, atomically) but before the chunks were removed.
            shutil.rmtree(partial)
            return meta
        raise ValueError(f"{out} already holds a complete dataset; choose another --out or delete it")
    if partial.exists():
        if not resume:
            raise ValueError(f"{out} holds an interrupted collect; add --resume to finish it, or delete {partial}")
        saved = json.loads((partial / "config.json").read_text()) if (partial / "config.json").is_file() else None
        if saved != settings:
            raise ValueError(f"{out} was being collected with other settings or code ({saved}; now {settings}); "
                             "resume with the same flags and versions, or delete the folder")
    chunks = _chunks(cfg)
    todo = [c for c in chunks if not _chunk_path(partial, c[0], c[1]).exists()]
    # The chunks still to make, then the split arrays made from them (the chunks go once meta.json is written).
    per_row = row_bytes(cfg.render_size, rendered_pixels)
    require_free_space(out, per_row * cfg.episode_steps * (sum(c[2] for c in todo) + cfg.episodes + cfg.val_episodes),
                       f"the dataset {out}")
    if not partial.exists():
        partial.mkdir(parents=True)
        write_json_atomic(partial / "config.json", settings)
    if max_chunks is not None:
        todo = todo[:max_chunks]
    jobs = [(cfg, make_episode, split, first, count, str(partial)) for split, first, count in todo]
    start = time.time()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=sum(c[2] for c in todo), unit="ep", desc=desc)
    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            _run_chunk(job)
            if bar is not None:
                bar.update(job[4])
    else:
        # spawn: workers import only numpy/pymunk, whatever the parent has loaded (torch threads, fork safety).
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            for steps in pool.imap_unordered(_run_chunk, jobs):
                if bar is not None:
                    bar.update(steps // cfg.episode_steps)
    if bar is not None:
        bar.close()
    if any(not _chunk_path(partial, c[0], c[1]).exists() for c in chunks):
        return None
    splits = {}
    for split, total in (("train", cfg.episodes), ("val", cfg.val_episodes)):
        if total == 0:
            continue
        split_chunks = [c for c in chunks if c[0] == split]
        write_split(out / split, _iter_episodes(partial, split_chunks, cfg.episode_steps),
                    total * cfg.episode_steps, cfg.render_size, rendered_pixels=rendered_pixels)
        splits[split] = {"episodes": total, "steps": total * cfg.episode_steps}
    extra = {"collect": config, "collect_wall_s": round(time.time() - start, 1), **(settings_extra or {})}
    if rendered_pixels:
        extra["pixels"] = PIXELS_RENDERED
    meta = build_meta(cfg.render_size, policy, cfg.seed, splits, out, extra=extra)
    write_meta(out, meta)
    shutil.rmtree(partial)
    return meta
