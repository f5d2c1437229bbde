"""The metric slot layout of poses: a fixed orthonormal embedding of per-slot pose features.

Shared by the pose encoder (poses read from pixels) and the state encoder (the simulator's true
poses), so that both give the same slots for the same poses. With s = ``pos_scale_px`` and
r = 1 / ``angle_scale_rad``, the slot features before the embedding are

    background: (0, 0, 0, 0)                           constant (nothing in PushT moves it)
    goal zone:  block features of the goal-zone pose   constant (the zone is fixed)
    block:      w * ((x - 256) / s, (y - 256) / s, r cos a, r sin a)
    agent:      ((x - 256) / s, (y - 256) / s, 0, 0)

plus a constant one-hot slot identity, so each slot's direction is its own (the KNN graph reads
cosines). The embedding is orthonormal, so the squared distance between two frames' slots is
``(|d agent|^2 + w^2 |d block|^2) / s^2 + w^2 (2 r sin(da / 2))^2``: it grows with every pose
error, monotonically in the angle up to pi, and weighs 20 px like pi/9 as the success criterion does.
"""

from __future__ import annotations

from typing import Protocol

import torch

from envs.geometry import GOAL_ZONE_POSE, WORLD_SIZE

N_FEATURES = 4   # per-slot pose features before the embedding
N_SLOTS = 4


class PoseScales(Protocol):
    """The config fields the layout reads (``PoseEncoderConfig`` and ``StateEncoderConfig`` have them)."""

    slot_dim: int
    pos_scale_px: float     # s: this many px of position = one unit of slot distance
    angle_scale_rad: float  # 1 / r: this much block angle = one unit
    block_weight: float     # w: the block's features against the agent's
    embedding_seed: int


def check_scales(config: PoseScales) -> None:
    """Raise a ValueError for a slot_dim too small for the layout or a non-positive scale."""
    if config.slot_dim < N_FEATURES + N_SLOTS:
        raise ValueError(f"slot_dim must be >= {N_FEATURES + N_SLOTS}, got {config.slot_dim}")
    if config.pos_scale_px <= 0 or config.angle_scale_rad <= 0 or config.block_weight <= 0:
        raise ValueError("pos_scale_px, angle_scale_rad and block_weight must be > 0")


def pose_embedding(config: PoseScales) -> torch.Tensor:
    """(slot_dim, N_FEATURES + N_SLOTS) orthonormal columns: pose features, then the slot identity."""
    g = torch.Generator().manual_seed(config.embedding_seed)
    q, _ = torch.linalg.qr(torch.randn(config.slot_dim, N_FEATURES + N_SLOTS, generator=g, dtype=torch.float64))
    return q.to(torch.float32)


def pose_features(poses: torch.Tensor, config: PoseScales) -> torch.Tensor:
    """(B, >=5) agent x, y, block x, y, angle -> (B, 4 slots, N_FEATURES) the features of the module doc."""
    half = WORLD_SIZE / 2

    def block(x: torch.Tensor, y: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        r = 1.0 / config.angle_scale_rad
        return config.block_weight * torch.stack([(x - half) / config.pos_scale_px, (y - half) / config.pos_scale_px,
                                                  r * torch.cos(a), r * torch.sin(a)], dim=-1)

    ax, ay, bx, by, ang = (poses[:, i] for i in range(5))
    zeros = torch.zeros_like(ax)
    agent = torch.stack([(ax - half) / config.pos_scale_px, (ay - half) / config.pos_scale_px, zeros, zeros], dim=-1)
    goal = block(*(torch.full_like(ax, float(v)) for v in GOAL_ZONE_POSE))
    return torch.stack([torch.zeros_like(agent), goal, block(bx, by, ang), agent], dim=1)


def slots_from_poses(poses: torch.Tensor, config: PoseScales, embedding: torch.Tensor) -> torch.Tensor:
    """(B, >=5) poses -> (B, 4, slot_dim) slots; ``embedding`` = ``pose_embedding(config)``."""
    feats = pose_features(poses.to(torch.float32), config)
    ident = torch.eye(N_SLOTS, device=feats.device).expand(len(feats), -1, -1)
    return torch.cat([feats, ident], dim=-1) @ embedding.T


def poses_from_slots(slots: torch.Tensor, config: PoseScales, embedding: torch.Tensor) -> torch.Tensor:
    """(..., 4, slot_dim) -> (..., 5) the poses the agent and block slots hold (the inverse of
    ``slots_from_poses`` on encoded slots; a least-squares reading of predicted ones)."""
    feats = slots.to(torch.float32) @ embedding[:, :N_FEATURES]        # (..., 4, N_FEATURES)
    half = WORLD_SIZE / 2
    agent = feats[..., 3, 0:2] * config.pos_scale_px + half
    block = feats[..., 2, :] / config.block_weight
    xy = block[..., 0:2] * config.pos_scale_px + half
    angle = torch.atan2(block[..., 3], block[..., 2])
    return torch.cat([agent, xy, angle[..., None]], dim=-1)
