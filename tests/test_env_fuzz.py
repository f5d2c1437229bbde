"""Fuzzing the env's step with every kind of action a user or a planner may send.

Seeded envs made as a new user would (``gymnasium.make``), pixel and state
observations, both action modes: a few thousand steps of in-space, out-of-space,
huge, tiny, NaN, inf, wrongly shaped and non-numeric actions. Every step either
returns a finite observation inside the observation space, with ``info`` saying
how the action was clipped, or raises ``ValueError`` and leaves the simulation
exactly as it was; ``reset`` always brings back a valid start state.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from envs import ENV_ID, PushTEnv

pytestmark = pytest.mark.filterwarnings("ignore:pymunk .* orders simultaneous contacts:RuntimeWarning",
                                        "ignore::UserWarning")  # gymnasium's passive checker on odd actions

STEPS_PER_ENV = 800  # x 4 envs: 3,200 steps
RESET_EVERY = 200
BOXES = {"relative": (-1.0, 1.0), "absolute": (0.0, 512.0)}


def _random_action(rng: np.random.Generator, mode: str) -> tuple[Any, bool]:
    """(action, valid): one fuzzed action and whether the env must accept it (numbers of shape (2,))."""
    low, high = BOXES[mode]
    kind = rng.integers(12)
    sign = rng.choice([-1.0, 1.0], 2)
    if kind == 0:  # inside the space, as a planner sends
        return rng.uniform(low, high, 2), True
    if kind == 1:  # a little outside: a Gaussian sample past the bounds
        return rng.uniform(low - 0.5 * (high - low), high + 0.5 * (high - low), 2), True
    if kind == 2:  # huge, up to the largest float64
        return sign * 10.0 ** rng.uniform(3, 308, 2), True
    if kind == 3:  # tiny, denormals and zeros included
        return sign * np.array([10.0 ** rng.uniform(-323, -3), rng.choice([0.0, 5e-324, 1e-310])]), True
    if kind == 4:  # the gym-pusht habit: absolute px targets, whatever the mode
        return rng.uniform(0.0, 700.0, 2), True
    if kind == 5:  # the faces of the box exactly, other dtypes and containers
        return rng.choice([np.float32, np.float64, list])(np.array([low, high])[rng.integers(2, size=2)]), True
    if kind == 6:
        return np.array([rng.choice([np.nan, np.inf, -np.inf]), rng.uniform(low, high)])[rng.permutation(2)], False
    if kind == 7:
        return np.array([np.nan, np.inf]), False
    if kind == 8:  # wrong shapes
        return [np.zeros(3), np.zeros((1, 2)), np.float64(0.5), np.zeros(0), np.zeros((2, 2))][rng.integers(5)], False
    if kind == 9:  # not numbers
        return [["a", "b"], None, {"x": 1}, "0.5", object()][rng.integers(5)], False
    if kind == 10:  # integer actions (a user's literal)
        return np.array(rng.integers(-3, 600, 2)), True
    return rng.normal(0.0, 3.0, 2) * (high - low), True


def _check_observation(env: gym.Env, obs: Any) -> None:
    assert env.observation_space.contains(obs), "observation outside the observation space"
    if isinstance(obs, np.ndarray) and obs.dtype == np.float32:
        assert np.isfinite(obs).all(), obs


def _check_valid_start(raw: PushTEnv, seed: int) -> None:
    """After reset(seed): the start every fresh env draws for this seed, inside the reference's ranges."""
    state = raw.get_state()
    fresh = PushTEnv(obs_type="state", action_mode=raw.action_mode)
    fresh.reset(seed=seed)
    assert np.array_equal(state, fresh.get_state())
    assert np.all((50 <= state[0:2]) & (state[0:2] < 450)) and np.isfinite(state).all()


@pytest.mark.parametrize("obs_type", ["pixels", "state"])
@pytest.mark.parametrize("mode", ["relative", "absolute"])
def test_fuzzed_actions_never_crash_or_corrupt_the_env(obs_type: str, mode: str) -> None:
    rng = np.random.default_rng([7, len(obs_type), len(mode)])
    env = gym.make(ENV_ID, obs_type=obs_type, action_mode=mode, render_size=64)
    raw: PushTEnv = env.unwrapped
    low, high = BOXES[mode]
    seed = 100
    obs, _ = env.reset(seed=seed)
    _check_valid_start(raw, seed)
    counts = {"valid": 0, "clipped": 0, "refused": 0}
    for t in range(1, STEPS_PER_ENV + 1):
        action, valid = _random_action(rng, mode)
        before = raw.get_state()
        if not valid:
            with pytest.raises(ValueError, match="action must"):
                env.step(action)
            assert np.array_equal(raw.get_state(), before), "a refused action moved the world"
            counts["refused"] += 1
            continue
        obs, reward, terminated, truncated, info = env.step(action)
        _check_observation(env, obs)
        assert np.isfinite(raw.get_state()).all() and np.isfinite(reward)
        a = np.asarray(action, dtype=np.float64)
        expected = np.clip(a, low, high)
        assert np.array_equal(info["action_executed"], expected)
        assert info["action_clipped"] == bool(np.any(a != expected))
        counts["valid"] += 1
        counts["clipped"] += int(info["action_clipped"])
        if terminated or truncated or t % RESET_EVERY == 0:
            seed += 1
            obs, _ = env.reset(seed=seed)
            _check_observation(env, obs)
            _check_valid_start(raw, seed)
    # The fuzz covered every outcome, clipped and unclipped steps alike.
    assert counts["refused"] > 100 and counts["clipped"] > 100 and counts["valid"] - counts["clipped"] > 100, counts
    env.close()
