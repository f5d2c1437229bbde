"""The scripted expert: geometry helpers and that it really pushes the block towards its target."""

from __future__ import annotations

import json

import numpy as np

from envs.geometry import t_polygons
from wag_plan.expert import COLLECT_EXPERT, ExpertConfig, distance_to_t, evaluate_expert, segment_distance_to_t


def test_distances_to_the_t_match_dense_sampling() -> None:
    rng = np.random.default_rng(0)
    pose = np.array([250.0, 240.0, 0.7])
    p0, p1 = rng.uniform(50, 450, (200, 2)), rng.uniform(50, 450, (200, 2))
    exact = segment_distance_to_t(p0, p1, pose)
    t = np.linspace(0, 1, 2001)[:, None, None]
    dense = distance_to_t((p0 + t * (p1 - p0)).reshape(-1, 2), pose).reshape(len(t), -1).min(0)
    np.testing.assert_allclose(exact, dense, atol=0.3)
    assert (exact == 0).any() and (exact > 20).any()  # both crossing and clear segments are covered
    # Points inside either box are at distance 0, the vertices too.
    inside = np.concatenate(t_polygons(*pose)).mean(0, keepdims=True)
    assert distance_to_t(np.concatenate([inside, *t_polygons(*pose)]), pose).max() < 1e-9


def test_expert_moves_the_block_towards_its_target() -> None:
    # 8 fixed episodes from random starts, 60 steps each: the block must end closer to its
    # target pose in most of them (the full 300-step eval solves ~90%).
    res = evaluate_expert(ExpertConfig(), episodes=8, seed=123, max_steps=60)
    assert res.closer_fraction >= 0.75, res
    noisy = evaluate_expert(COLLECT_EXPERT, episodes=4, seed=7, max_steps=60)
    assert noisy.closer_fraction >= 0.5, noisy


def test_expert_is_deterministic_given_its_rng() -> None:
    a = evaluate_expert(COLLECT_EXPERT, episodes=2, seed=5, max_steps=40)
    b = evaluate_expert(COLLECT_EXPERT, episodes=2, seed=5, max_steps=40)
    assert json.dumps(a.to_json()) == json.dumps(b.to_json())  # NaN-safe equality
