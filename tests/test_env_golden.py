"""The PushT world against the reference (gym-pusht), determinism and exact state restore.

tests/golden/pusht_reference.npz was recorded with gym-pusht 0.1.8 (pymunk 6.11)
by tests/golden/make_golden.py. pymunk >= 7.4 orders simultaneous contact pairs
differently in its solver, so there the trajectories are compared only up to the
first step in which two shape pairs touched (recorded per step in the file);
with pymunk < 7.4 they are compared whole.

gym-pusht never clips its actions, and half of the recorded trajectories send
absolute targets outside Box(0, 512) (their pushers leave the arena through a
wall), which ``PushTEnv.step`` clips. So the physics is compared through
``step_target`` (the targets exactly as recorded), and ``step`` against the
reference up to each trajectory's first target outside the space.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from envs import PushTEnv
from envs.physics import REFERENCE_EXACT

pytestmark = pytest.mark.filterwarnings("ignore:pymunk .* orders simultaneous contacts:RuntimeWarning")

GOLDEN = np.load(Path(__file__).parent / "golden" / "pusht_reference.npz")
N_TRAJ = len(GOLDEN["starts"])
TOL = 1e-10  # px / rad: "float precision" (the measured deviation is 0.0: bit for bit)


def _compared_rows(index: int) -> int:
    """How many observation rows (reset + steps) this pymunk can be compared on."""
    pairs = GOLDEN["max_pairs"][index]
    if REFERENCE_EXACT or not (pairs >= 2).any():
        return len(pairs)
    return int(np.argmax(pairs >= 2))


def _inside_space(actions: np.ndarray) -> np.ndarray:
    """(T, 2) absolute targets -> (T,) bool: inside the absolute action space Box(0, 512)."""
    return ((actions >= 0.0) & (actions <= 512.0)).all(axis=1)


def _replay(index: int, n_rows: int, through_step: bool = False) -> dict[str, np.ndarray]:
    """The recorded targets replayed from the recorded start: through ``step_target`` (exactly as
    recorded), or ``through_step`` (the agent's API, which clips into the action space)."""
    env = PushTEnv(obs_type="state", action_mode="absolute")
    _, info = env.reset(options={"state": GOLDEN["starts"][index]})
    sims, covs = [env.get_state()], [info["coverage"]]
    for action in GOLDEN["actions"][index][: n_rows - 1]:
        _, _, _, _, info = env.step(action) if through_step else env.step_target(action)
        sims.append(env.get_state())
        covs.append(info["coverage"])
    sims = np.array(sims)
    obs = np.concatenate([sims[:, :4], np.mod(sims[:, 4:5], 2 * np.pi)], axis=1)
    return {"obs": obs, "agent_vel": sims[:, 5:7], "block_angle_raw": sims[:, 4], "coverage": np.array(covs)}


@pytest.mark.parametrize("index", range(N_TRAJ))
def test_trajectory_matches_reference(index):
    n = _compared_rows(index)
    ours = _replay(index, n)
    for key in ("obs", "agent_vel", "block_angle_raw", "coverage"):
        np.testing.assert_allclose(ours[key], GOLDEN[key][index][:n], rtol=0, atol=TOL, err_msg=key)


@pytest.mark.parametrize("index", range(N_TRAJ))
def test_step_matches_reference_inside_the_action_space(index):
    # Bit for bit while every target is inside Box(0, 512); beyond, step clips (the reference does not).
    inside = _inside_space(GOLDEN["actions"][index])
    first_outside = len(inside) if inside.all() else int(np.argmin(inside))
    n = min(_compared_rows(index), first_outside + 1)
    ours = _replay(index, n, through_step=True)
    for key in ("obs", "agent_vel", "block_angle_raw", "coverage"):
        np.testing.assert_allclose(ours[key], GOLDEN[key][index][:n], rtol=0, atol=TOL, err_msg=key)


def test_step_clips_the_targets_the_reference_executed_outside_the_space():
    index = 3  # "noisy" pusher leaving the arena: its 10th target is the first outside Box(0, 512)
    actions = GOLDEN["actions"][index]
    k = int(np.argmin(_inside_space(actions)))
    env = PushTEnv(obs_type="state", action_mode="absolute")
    env.reset(options={"state": GOLDEN["starts"][index]})
    for action in actions[:k]:
        assert not env.step(action)[4]["action_clipped"]
    before = env.get_state()
    _, _, _, _, info = env.step(actions[k])
    clipped = np.clip(actions[k], 0.0, 512.0)
    assert info["action_clipped"] and np.array_equal(info["action_executed"], clipped)
    assert not np.array_equal(clipped, actions[k])
    # What step did is step_target of the clipped target; the recorded target leads elsewhere.
    twin = PushTEnv(obs_type="state", action_mode="absolute")
    twin.reset(options={"sim_state": before})
    twin.step_target(clipped)
    assert np.array_equal(env.get_state()[:2], twin.get_state()[:2])
    twin.reset(options={"sim_state": before})
    twin.step_target(actions[k])
    assert not np.allclose(env.get_state()[:2], twin.get_state()[:2], atol=1e-3)


def test_n_contacts_counts_agent_block_contacts():
    # Trajectory 9 only ever has the agent touching the block (one pair at most).
    env = PushTEnv(obs_type="state", action_mode="absolute")
    env.reset(options={"state": GOLDEN["starts"][9]})
    counts = [env.step(a)[4]["n_contacts"] for a in GOLDEN["actions"][9]]
    touching = GOLDEN["max_pairs"][9][1:] >= 1
    assert np.array_equal(np.array(counts) > 0, touching) and touching.sum() > 100


def test_golden_data_is_contact_rich_and_compared():
    # Guards the test above against comparing (almost) nothing under any pymunk version.
    compared_contact_steps = sum(int((GOLDEN["max_pairs"][i][: _compared_rows(i)] >= 1).sum()) for i in range(N_TRAJ))
    assert compared_contact_steps >= (1000 if REFERENCE_EXACT else 200)
    moved = np.abs(np.diff(GOLDEN["obs"][:, :, 2:4], axis=1)).sum()
    assert moved > 5000  # px of block motion in the recording


def test_seeded_resets_match_reference():
    # Same seed, same draws (gym-pusht >= 0.1.6 uses np_random in the same order).
    env = PushTEnv(obs_type="state")
    for seed, expected in zip(GOLDEN["seeds"], GOLDEN["seeded_starts"]):
        env.reset(seed=int(seed))
        s = env.get_state()
        ours = np.r_[s[:4], s[4] % (2 * np.pi)]
        np.testing.assert_allclose(ours, expected, rtol=0, atol=TOL)


def test_legacy_reset_example():
    # gym-pusht's documented quirk: the angle is set after the position, about the centre of gravity.
    env = PushTEnv(obs_type="state")
    obs, _ = env.reset(options={"state": [0.0, 10.0, 20.0, 30.0, 1.0]})
    np.testing.assert_allclose(obs[:5], [0.0, 10.0, 57.866196, 50.686398, 1.0], atol=1e-4)
    np.testing.assert_allclose(env.get_state()[:5], GOLDEN["obs"][4][0], rtol=0, atol=TOL)


def test_relative_actions_equal_absolute_targets():
    rel = PushTEnv(obs_type="state", action_mode="relative")
    ab = PushTEnv(obs_type="state", action_mode="absolute")
    start = GOLDEN["starts"][9]
    rel.reset(options={"state": start})
    ab.reset(options={"state": start})
    for action in GOLDEN["actions"][9][:40]:
        agent = rel.get_state()[:2]
        rel.step(((action - agent) / 100.0).astype(np.float64))
        ab.step(agent + 100.0 * ((action - agent) / 100.0))
        assert np.array_equal(rel.get_state(), ab.get_state())


def _rollout(env: PushTEnv, seed: int, actions: np.ndarray):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, _, _, _, _ = env.step(a)
        out.append(obs)
    return out, env.get_state()


def test_determinism_bit_identical_states_and_images():
    actions = np.random.default_rng(5).uniform(-0.4, 0.4, (60, 2)).astype(np.float32)
    a_obs, a_state = _rollout(PushTEnv(obs_type="dict", render_size=64), 11, actions)
    env = PushTEnv(obs_type="dict", render_size=64)
    _rollout(env, 3, actions[:7])  # history in the same instance must not matter after reset(seed)
    b_obs, b_state = _rollout(env, 11, actions)
    assert np.array_equal(a_state, b_state)
    for x, y in zip(a_obs, b_obs):
        assert np.array_equal(x["pixels"], y["pixels"]) and np.array_equal(x["state"], y["state"])
    _, c_state = _rollout(PushTEnv(obs_type="dict"), 12, actions)
    assert not np.array_equal(a_state, c_state)


def test_random_reset_uses_np_random_with_reference_ranges():
    env = PushTEnv(obs_type="state")
    agents = []
    for seed in range(200):
        env.reset(seed=seed)
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed)))
        drawn = [rng.integers(50, 450), rng.integers(50, 450), rng.integers(100, 400), rng.integers(100, 400),
                 rng.uniform(-np.pi, np.pi)]
        assert all(50 <= v < 450 for v in drawn[:2]) and all(100 <= v < 400 for v in drawn[2:4])
        ref = PushTEnv(obs_type="state")
        ref.reset(options={"state": drawn})
        assert np.array_equal(env.get_state(), ref.get_state())
        agents.append(env.get_state()[:2])
    agents = np.array(agents)
    assert agents.min() >= 50 and agents.max() < 450 and np.all(agents == np.round(agents))
    assert agents.max() - agents.min() > 300  # spread over the range, not a constant


@pytest.mark.parametrize("index", [0, 2, 6, 8])
def test_set_state_round_trip_continues_bit_for_bit(index):
    actions = GOLDEN["actions"][index]
    a = PushTEnv(obs_type="state", action_mode="absolute")
    b = PushTEnv(obs_type="state", action_mode="absolute")
    for env in (a, b):
        env.reset(options={"state": GOLDEN["starts"][index]})
        for action in actions[:25]:
            env.step_target(action)
    snapshot = b.get_state()
    b.set_state(snapshot)
    assert np.array_equal(b.get_state(), snapshot)
    for action in actions[25:75]:
        a.step_target(action)
        b.step_target(action)
        assert np.array_equal(a.get_state(), b.get_state())


def test_restore_into_fresh_world_tolerance():
    """A snapshot restored into a new world loses pymunk's cached contacts (documented in PushTEnv).

    Measured: the agent stays bit-exact, the block too while one contact point
    pushes it; with several contact points the block differs after one step by
    a median ~2e-3 px.
    """
    one_step = []
    for index in range(N_TRAJ):
        actions = GOLDEN["actions"][index]
        for k in (10, 30, 50):
            a = PushTEnv(obs_type="state", action_mode="absolute")
            a.reset(options={"state": GOLDEN["starts"][index]})
            for action in actions[:k]:
                a.step_target(action)
            b = PushTEnv(obs_type="state", action_mode="absolute")
            b.reset(options={"sim_state": a.get_state()})
            assert np.array_equal(b.get_state(), a.get_state())
            for t, action in enumerate(actions[k:k + 50]):
                a.step_target(action)
                b.step_target(action)
                sa, sb = a.get_state(), b.get_state()
                assert np.array_equal(sa[[0, 1, 5, 6]], sb[[0, 1, 5, 6]])  # the kinematic agent: exact
                if t == 0:
                    one_step.append(np.abs(sa[2:5] - sb[2:5]).max())
    assert np.median(one_step) < 0.05
    # Single-contact pushing (golden trajectory 9 never has two pairs touching): exact.
    assert GOLDEN["max_pairs"][9].max() == 1
    a = PushTEnv(obs_type="state", action_mode="absolute")
    a.reset(options={"state": GOLDEN["starts"][9]})
    for action in GOLDEN["actions"][9][:30]:
        a.step(action)
    b = PushTEnv(obs_type="state", action_mode="absolute")
    b.reset(options={"sim_state": a.get_state()})
    for action in GOLDEN["actions"][9][30:80]:
        a.step(action)
        b.step(action)
        assert np.array_equal(a.get_state(), b.get_state())
