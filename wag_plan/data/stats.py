"""What a dataset holds: counts, contact rate, how hard its 25-step goals are, and a preview image."""

from __future__ import annotations

import os
from typing import Any

import cv2
import numpy as np

from envs import goal_errors
from envs.geometry import SUCCESS_ANGLE_RAD, SUCCESS_POS_PX, angle_distance, t_polygons
from wag_plan.atomic_io import write_png_atomic
from wag_plan.data.format import PushTDataset
from wag_plan.data.windows import window_starts

GOAL_OFFSET = 25  # env steps between an evaluation start and its goal (REFERENCE.md section 3)


def nontrivial_goals(start: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Whether each goal needs the block moved: start, goal (n, 7) state rows -> (n,) bool, True where
    the block moves at least 20 px or turns at least pi/9 between them."""
    moved = np.hypot(*(goal[:, 2:4] - start[:, 2:4]).T) >= SUCCESS_POS_PX
    return moved | (angle_distance(goal[:, 4], start[:, 4]) >= SUCCESS_ANGLE_RAD)


def dataset_stats(root: str | os.PathLike, goal_offset: int = GOAL_OFFSET) -> dict[str, Any]:
    """Statistics over all splits.

    ``windows``: start rows with a goal ``goal_offset`` steps later in the same
    episode (the evaluation's start/goal pairs); ``nontrivial_window_fraction``:
    share of those in which the block moves at least 20 px or turns at least
    pi/9 (so doing nothing fails the goal); ``goal_distance_px``: their median
    start-to-goal distance (agent and block xy jointly, the criterion's norm).
    """
    ds = PushTDataset(root)
    episodes = steps = windows = nontrivial = contact_rows = 0
    contact_known = True
    distances: list[np.ndarray] = []
    actions: list[np.ndarray] = []
    splits: dict[str, dict[str, int]] = {}
    for name in ds.split_names:
        split = ds[name]
        splits[name] = {"episodes": split.n_episodes, "steps": split.n_steps}
        episodes += split.n_episodes
        steps += split.n_steps
        state = np.asarray(split.state, dtype=np.float64)
        starts = window_starts(split.episode_ends, goal_offset + 1, 1)
        start, goal = state[starts], state[starts + goal_offset]
        windows += len(starts)
        nontrivial += int(nontrivial_goals(start, goal).sum())
        distances.append(goal_errors(start, goal)[0])
        actions.append(np.asarray(split.action_rel, dtype=np.float64))
        if split.contacts is None:
            contact_known = False
        else:
            contact_rows += int((np.asarray(split.contacts) > 0).sum())
    all_actions = np.concatenate(actions)
    all_distances = np.concatenate(distances)
    return {
        "episodes": episodes,
        "steps": steps,
        "splits": splits,
        "contact_fraction": contact_rows / steps if contact_known else None,
        "windows": windows,
        "goal_offset": goal_offset,
        "nontrivial_window_fraction": nontrivial / windows if windows else None,
        "goal_distance_px": float(np.median(all_distances)) if windows else None,
        "action_std": float(all_actions.std(0).mean()),
        "action_abs_mean": float(np.abs(all_actions).mean()),
    }


def _preview_tile(split, row: int, tile: int, goal_offset: int) -> np.ndarray:
    """Frame ``row`` enlarged to ``tile`` px, with the block's path over the next ``goal_offset``
    steps of its episode (yellow) and its pose at the end of that path (red outline)."""
    image = cv2.resize(np.asarray(split.pixels[row]), (tile, tile), interpolation=cv2.INTER_NEAREST)
    _, end = split.episode_bounds(int(split.episode_index(np.array([row]))[0]))
    state = np.asarray(split.state[row:min(end, row + goal_offset + 1)], dtype=np.float64)
    scale = tile / 512.0
    path = np.round(state[:, 2:4] * scale).astype(np.int32)
    cv2.polylines(image, [path.reshape(-1, 1, 2)], False, (255, 220, 0), 1, cv2.LINE_AA)
    for poly in t_polygons(*state[-1, 2:5]):
        cv2.polylines(image, [np.round(poly * scale).astype(np.int32).reshape(-1, 1, 2)], True, (220, 0, 0), 1,
                      cv2.LINE_AA)
    return image


def write_preview(root: str | os.PathLike, png: str | os.PathLike, grid: int = 4, tile: int = 128,
                  split: str = "train", goal_offset: int = GOAL_OFFSET) -> None:
    """A ``grid`` x ``grid`` mosaic of frames spread evenly over ``split``, each ``tile`` px, with the
    block's next ``goal_offset`` poses overlaid (written atomically)."""
    data = PushTDataset(root)[split]
    rows = np.linspace(0, data.n_steps - 1, grid * grid).astype(np.int64)
    tiles = [_preview_tile(data, int(r), tile, goal_offset) for r in rows]
    mosaic = np.concatenate([np.concatenate(tiles[i * grid:(i + 1) * grid], axis=1) for i in range(grid)], axis=0)
    write_png_atomic(png, cv2.cvtColor(mosaic, cv2.COLOR_RGB2BGR))
