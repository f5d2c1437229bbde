"""Import a Diffusion Policy / LeRobot PushT zarr (``data/state``, ``data/action``, ``meta/episode_ends``).

The zarr holds states and absolute actions but no exact simulator snapshots,
so each episode is re-simulated in our world from its first state with the
recorded actions; frames, contacts and snapshots come from that replay, and
the largest gap between replayed and recorded states is reported.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from envs import PushTEnv
from envs.geometry import GOAL_ZONE_POSE
from envs.physics import SIM_STATE_DIM
from wag_plan.data.collect import build_meta, empty_rows, record_step
from wag_plan.data.format import write_meta, write_split


def _replay(states: np.ndarray, actions: np.ndarray, render_size: int) -> tuple[dict[str, np.ndarray], float]:
    """Re-simulate one episode. states: (T, 5) recorded before each action; actions: (T, 2) px,
    executed as recorded (gym-pusht never clips them into its action space; ``record_step``)."""
    env = PushTEnv(obs_type="state", action_mode="absolute", render_size=render_size)
    # Place the first recorded pose exactly (a fresh world, velocities zero: the zarr has none).
    # Not options["state"]: the reference's set-state order moves the block by its centre-of-
    # gravity offset whenever the angle is not 0, so a recorded pose would not come back.
    start = np.zeros(SIM_STATE_DIM)
    start[:5] = states[0, :5]
    obs, _ = env.reset(options={"sim_state": start})
    rows = empty_rows(len(states), render_size)
    target = np.asarray(GOAL_ZONE_POSE, np.float32)  # the DP demos pursue the fixed goal zone
    deviation = 0.0
    for t in range(len(states)):
        sim = env.get_state()
        deviation = max(deviation, float(np.abs(sim[:5] - states[t, :5]).max()))
        obs = record_step(rows, t, env, obs, sim, actions[t].astype(np.float32), target)
    return rows, deviation


def import_zarr(src: str | os.PathLike, out: str | os.PathLike, render_size: int = 64, val_episodes: int = 10,
                progress: bool = True) -> dict[str, Any]:
    """Convert the zarr at ``src`` into a dataset at ``out`` (the last ``val_episodes`` episodes are val)."""
    src, out = Path(src), Path(out)
    if not src.exists():
        raise FileNotFoundError(f"zarr store not found: {src}")
    if (out / "meta.json").exists():
        raise ValueError(f"{out} already holds a complete dataset; choose another --out or delete it")
    try:
        import zarr
    except ImportError as err:
        raise ValueError("import-zarr needs the zarr package: pip install 'wag-plan[zarr]'") from err
    root = zarr.open_group(str(src), mode="r")
    try:
        states = np.asarray(root["data/state"][:], dtype=np.float64)
        actions = np.asarray(root["data/action"][:], dtype=np.float64)
        ends = np.asarray(root["meta/episode_ends"][:], dtype=np.int64)
    except KeyError as err:
        raise ValueError(f"{src} lacks {err}: a PushT zarr has data/state, data/action and meta/episode_ends") \
            from err
    if states.ndim != 2 or states.shape[1] < 5 or actions.shape != (len(states), 2):
        raise ValueError(f"{src}: expected data/state (T, 5) and data/action (T, 2), got {states.shape} and "
                         f"{actions.shape}")
    if len(ends) == 0 or int(ends[-1]) != len(states) or np.any(np.diff(np.concatenate([[0], ends])) <= 0):
        raise ValueError(f"{src}: meta/episode_ends {ends[:5]}... must increase to the row count {len(states)}")
    if not 0 <= val_episodes < len(ends):
        raise ValueError(f"val_episodes must be in [0, {len(ends) - 1}], got {val_episodes}")
    begins = np.concatenate([[0], ends[:-1]])
    episodes = list(zip(begins.tolist(), ends.tolist()))
    split_of = {"train": episodes[:len(episodes) - val_episodes], "val": episodes[len(episodes) - val_episodes:]}
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(episodes), unit="ep", desc="import-zarr")
    deviation = 0.0

    def replayed(pairs: list[tuple[int, int]]):
        nonlocal deviation
        for b, e in pairs:
            rows, dev = _replay(states[b:e], actions[b:e], render_size)
            deviation = max(deviation, dev)
            if bar is not None:
                bar.update(1)
            yield rows

    splits = {}
    for name, pairs in split_of.items():
        if pairs:
            steps = sum(e - b for b, e in pairs)
            write_split(out / name, replayed(pairs), steps, render_size)
            splits[name] = {"episodes": len(pairs), "steps": steps}
    if bar is not None:
        bar.close()
    meta = build_meta(render_size, {"name": "zarr_import", "source": str(src)}, 0, splits, out,
                      extra={"import": {"source": str(src), "max_state_deviation": deviation}})
    write_meta(out, meta)
    return meta
