"""The encoder as the planner's ruler: does slot distance grow with pose distance?

Controlled moves away from random base states (the agent still and away from the block unless
it is the one moved): the block translated 0-150 px, turned 0-pi, both at once, and the agent
moved 0-150 px. Each moved frame's slot MSE to its base frame is ranked against the state cost of
the move (joint position error / 20 px + angle error / (pi/9), the oracle's cost). A ruler a planner
can trust ranks every sweep near-perfectly: Spearman per base state, averaged, and pooled over all.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from envs.geometry import SUCCESS_ANGLE_RAD, SUCCESS_POS_PX, goal_errors
from envs.render import PushTRenderer
from wag_plan.atomic_io import write_png_atomic
from wag_plan.encoders.protocol import ObjectEncoder

SWEEPS = ("block_translation", "block_rotation", "block_mixed", "agent_translation")
_COLOURS = {"block_translation": (48, 130, 245), "block_rotation": (75, 180, 60), "block_mixed": (180, 30, 145),
            "agent_translation": (255, 90, 0)}  # BGR
MAX_MOVE_PX = 150.0
_LO, _HI = 40.0, 472.0  # moved poses stay inside the arena


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Rank correlation of two 1-d arrays of continuous values (ties broken by order)."""
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def _base_states(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 7) block xy in [160, 352], any angle; the agent >= 150 px from the block's origin."""
    out = []
    while len(out) < n:
        s = np.zeros(7)
        s[2:4] = rng.uniform(160, 352, 2)
        s[4] = rng.uniform(-math.pi, math.pi)
        s[0:2] = rng.uniform(_LO, _HI, 2)
        if np.linalg.norm(s[0:2] - s[2:4]) >= 150:
            out.append(s)
    return np.array(out)


def _moves(base: np.ndarray, sweep: str, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 7) moved copies of one base state (moves that would leave the arena are redrawn)."""
    moved = []
    while len(moved) < n:
        s = base.copy()
        direction = rng.uniform(0, 2 * math.pi)
        step = rng.uniform(0, MAX_MOVE_PX) * np.array([math.cos(direction), math.sin(direction)])
        turn = rng.uniform(-math.pi, math.pi)
        if sweep == "block_translation":
            s[2:4] += step
        elif sweep == "block_rotation":
            s[4] += turn
        elif sweep == "block_mixed":
            s[2:4] += step
            s[4] += turn
        else:
            s[0:2] += step
        if np.all((s[0:4] >= _LO) & (s[0:4] <= _HI)):
            moved.append(s)
    return np.array(moved)


def ruler_sweeps(encoder: ObjectEncoder, n_bases: int = 40, moves_per_base: int = 30, seed: int = 0,
                 image_size: int = 64, png: str | Path | None = None) -> dict[str, Any]:
    """Spearman(slot MSE, state cost) of each sweep; returns ``ruler_<sweep>_spearman`` (the mean over
    base states) and ``ruler_<sweep>_pooled`` (all moves of all bases ranked together)."""
    rng = np.random.default_rng(seed)
    renderer = PushTRenderer(image_size)
    bases = _base_states(n_bases, rng)
    res: dict[str, Any] = {"ruler_bases": n_bases, "ruler_moves_per_base": moves_per_base}
    points: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for sweep in SWEEPS:
        latent, state, per_base = [], [], []
        for base in bases:
            moved = _moves(base, sweep, moves_per_base, rng)
            states = np.concatenate([base[None], moved])
            with torch.no_grad():
                slots = encoder.encode(pixels=np.stack([renderer.frame(s) for s in states]),
                                       state=states.astype(np.float32)).cpu().numpy().astype(np.float64)
            lat = ((slots[1:] - slots[:1]) ** 2).mean(axis=(1, 2))
            pos, ang = goal_errors(moved, base[None])
            cost = pos / SUCCESS_POS_PX + ang / SUCCESS_ANGLE_RAD
            per_base.append(spearman(lat, cost))
            latent.append(lat)
            state.append(cost)
        latent_all, state_all = np.concatenate(latent), np.concatenate(state)
        res[f"ruler_{sweep}_spearman"] = float(np.mean(per_base))
        res[f"ruler_{sweep}_pooled"] = spearman(latent_all, state_all)
        points[sweep] = (state_all, latent_all)
    if png is not None:
        write_png_atomic(png, _plot(points, getattr(encoder, "kind", "encoder")))
    return res


def _plot(points: dict[str, tuple[np.ndarray, np.ndarray]], title: str, size: int = 360) -> np.ndarray:
    """One scatter panel per sweep: x = state cost, y = slot MSE (each scaled to its panel)."""
    panels = []
    for sweep, (x, y) in points.items():
        img = np.full((size, size, 3), 255, np.uint8)
        m = 36
        cv2.rectangle(img, (m, m), (size - 8, size - m), (0, 0, 0), 1)
        xs = m + (x / max(x.max(), 1e-9)) * (size - 8 - m)
        ys = (size - m) - (y / max(y.max(), 1e-12)) * (size - 2 * m)
        for px, py in zip(xs.astype(int), ys.astype(int)):
            cv2.circle(img, (int(px), int(py)), 2, _COLOURS[sweep], -1, cv2.LINE_AA)
        cv2.putText(img, f"{sweep} rho={spearman(y, x):.3f}", (m, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
        cv2.putText(img, f"state cost (0..{x.max():.1f})", (m, size - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (0, 0, 0), 1)
        cv2.putText(img, "slot MSE", (2, m - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        panels.append(img)
    strip = np.concatenate(panels, axis=1)
    head = np.full((28, strip.shape[1], 3), 255, np.uint8)
    cv2.putText(head, f"{title}: slot MSE to the base frame against the state cost of the move", (8, 20),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    return np.concatenate([head, strip], axis=0)
