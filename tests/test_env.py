"""The PushT env's API: spaces, registration, actions, goals and success, coverage, rendering."""

from __future__ import annotations

import math
import subprocess
import sys

import cv2
import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs
from envs import ENV_ID, PushTEnv, PushTRenderer
from envs import render as R
from envs.geometry import (GOAL_ZONE_POSE, T_AREA, _BOXES, _convex_overlap_area, _t_boxes, goal_errors,
                           goal_errors_scalar, goal_zone_coverage, is_goal_reached, t_polygons)

pytestmark = pytest.mark.filterwarnings("ignore:pymunk .* orders simultaneous contacts:RuntimeWarning")
TWO_PI = 2 * math.pi


# --- registration, spaces, check_env ---------------------------------------------------------
# Positions and velocities are unbounded on purpose (the agent walks through walls, even with
# clipped actions), so gymnasium's "infinite bound" warnings are expected and silenced here only.
@pytest.mark.filterwarnings("ignore:.*Box observation space (minimum|maximum) value is")
# Box(0, 512) is the reference's absolute action space; gymnasium only recommends normalised ones.
@pytest.mark.filterwarnings("ignore:.*we recommend using a symmetric and normalized space")
@pytest.mark.parametrize("obs_type", ["state", "pixels", "dict"])
@pytest.mark.parametrize("action_mode", ["relative", "absolute"])
def test_check_env(obs_type, action_mode):
    env = gym.make(ENV_ID, obs_type=obs_type, action_mode=action_mode, render_mode="rgb_array")
    check_env(env.unwrapped)  # made through the registry: it has a spec, so render modes are checked too


def test_registration_and_time_limit():
    spec = gym.spec(ENV_ID)
    assert spec.max_episode_steps == 300
    env = gym.make(ENV_ID, obs_type="state", render_size=96)
    obs, info = env.reset(seed=0, options={"state": [100.0, 100.0, 400.0, 400.0, 0.0]})
    assert obs.shape == (7,) and obs.dtype == np.float32
    steps, truncated, terminated = 0, False, False
    while not (truncated or terminated):
        obs, reward, terminated, truncated, info = env.step(np.zeros(2, np.float32))
        steps += 1
    assert (steps, truncated, terminated) == (300, True, False)
    pixel_env = gym.make(ENV_ID, render_size=96)
    assert pixel_env.reset(seed=0)[0]["pixels"].shape == (96, 96, 3)


def test_importing_envs_or_wag_plan_registers_without_torch():
    code = ("import sys, gymnasium as gym; import envs; gym.spec('wag_plan/PushT-v0'); "
            "assert 'torch' not in sys.modules and 'wag_plan' not in sys.modules, 'envs imported torch/wag_plan'")
    subprocess.run([sys.executable, "-W", "ignore", "-c", code], check=True, cwd=envs.__path__[0] + "/..")
    code = "import gymnasium as gym; import wag_plan; gym.spec('wag_plan/PushT-v0')"
    subprocess.run([sys.executable, "-W", "ignore", "-c", code], check=True, cwd=envs.__path__[0] + "/..")


def test_make_vec():
    vec = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="sync", obs_type="state")
    obs, info = vec.reset(seed=[1, 2])
    assert obs.shape == (2, 7) and not np.array_equal(obs[0], obs[1])
    obs, reward, terminated, truncated, info = vec.step(np.zeros((2, 2), np.float32))
    assert obs.shape == (2, 7) and reward.shape == (2,) and info["pos_error"].shape == (2,)
    vec.close()
    vec = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="sync", render_size=64)
    obs, _ = vec.reset(seed=0)
    assert obs["pixels"].shape == (2, 64, 64, 3) and obs["proprio"].shape == (2, 4)
    vec.close()


@pytest.mark.parametrize("size", [64, 96, 224])
def test_pixel_shapes_and_dtypes(size):
    for obs_type in ("pixels", "dict"):
        env = PushTEnv(obs_type=obs_type, render_size=size, render_mode="rgb_array")
        obs, _ = env.reset(seed=0)
        obs2, *_ = env.step(env.action_space.sample())
        for o in (obs, obs2):
            pixels = o if obs_type == "pixels" else o["pixels"]
            assert pixels.shape == (size, size, 3) and pixels.dtype == np.uint8
            assert env.observation_space.contains(o)
        frame = env.render()
        assert frame.shape == (size, size, 3) and frame.dtype == np.uint8
        assert np.array_equal(frame, obs2 if obs_type == "pixels" else obs2["pixels"])
        if obs_type == "dict":
            s = env.world.observation_state()
            np.testing.assert_array_equal(obs2["proprio"], np.float32([s[0], s[1], s[5], s[6]]))
    assert PushTEnv(render_mode=None).render() is None


def test_state_observation_layout():
    env = PushTEnv(obs_type="state")
    obs, _ = env.reset(options={"sim_state": [10, 20, 300, 310, -0.5, 1, 2, 0, 0, 0]})
    np.testing.assert_allclose(obs, [10, 20, 300, 310, TWO_PI - 0.5, 1, 2], rtol=1e-6)


# --- actions -----------------------------------------------------------------------------------
@pytest.mark.parametrize("bad, message", [
    ([np.nan, 0.0], "finite"), ([0.0, np.inf], "finite"), ([0.1, 0.2, 0.3], "shape"),
    ([[0.1, 0.2]], "shape"), (0.5, "shape"), (["a", "b"], "numbers"), (None, "shape"),
])
def test_bad_actions_raise_and_leave_state_untouched(bad, message):
    for mode in ("relative", "absolute"):
        env = PushTEnv(obs_type="state", action_mode=mode)
        env.reset(seed=0)
        env.step(np.zeros(2) if mode == "relative" else np.array([200.0, 200.0]))
        before = env.get_state()
        with pytest.raises(ValueError, match=message):
            env.step(bad)
        assert np.array_equal(env.get_state(), before)


@pytest.mark.parametrize("mode, action, executed", [
    ("relative", [600.0, 256.0], [1.0, 1.0]), ("relative", [1e9, -1e9], [1.0, -1.0]),
    ("relative", [-1.5, 0.25], [-1.0, 0.25]), ("absolute", [-50.0, 700.0], [0.0, 512.0]),
    ("absolute", [1e300, 100.0], [512.0, 100.0]),
])
def test_out_of_space_actions_are_clipped_and_reported(mode, action, executed):
    env, twin = PushTEnv(obs_type="state", action_mode=mode), PushTEnv(obs_type="state", action_mode=mode)
    for e in (env, twin):
        e.reset(seed=3)
    obs, _, _, _, info = env.step(np.array(action))
    assert info["action_clipped"] is True
    assert info["action_executed"].dtype == np.float64 and info["action_executed"].tolist() == executed
    _, _, _, _, twin_info = twin.step(np.array(executed))  # exactly what the clipped step executed
    assert twin_info["action_clipped"] is False
    assert np.array_equal(env.get_state(), twin.get_state()) and np.isfinite(obs).all()


@pytest.mark.parametrize("mode, action", [
    ("relative", [1.0, -1.0]), ("relative", [0.3, -0.999999]), ("relative", [5e-324, -0.0]),
    ("absolute", [0.0, 512.0]), ("absolute", [123.456789, 0.001]),
])
def test_in_space_actions_are_executed_exactly(mode, action):
    # The box's faces included: the clip changes nothing inside (the golden replays rely on it).
    env = PushTEnv(obs_type="state", action_mode=mode)
    env.reset(seed=4)
    before = env.get_state()
    _, _, _, _, info = env.step(np.array(action))
    assert info["action_clipped"] is False and info["action_executed"].tolist() == action
    raw = PushTEnv(obs_type="state", action_mode=mode)
    raw.reset(options={"sim_state": before})
    target = np.array(action) if mode == "absolute" else before[:2] + 100.0 * np.array(action)
    raw.world.step_to_target(*target)
    assert np.array_equal(env.get_state(), raw.get_state())


def test_step_target_executes_targets_as_given():
    env = PushTEnv(obs_type="state", action_mode="relative")
    env.reset(options={"state": [480.0, 256.0, 200.0, 200.0, 0.0]})
    _, _, _, _, info = env.step_target(np.array([650.0, 256.0]))  # outside Box(0, 512), not clipped
    assert info["action_clipped"] is False and info["action_executed"].tolist() == [650.0, 256.0]
    for _ in range(60):
        env.step_target([650.0, 256.0])
    np.testing.assert_allclose(env.get_state()[:2], [650.0, 256.0], atol=1e-3)
    before = env.get_state()
    for bad in ([np.nan, 1.0], [1.0, 2.0, 3.0]):
        with pytest.raises(ValueError, match="target must"):
            env.step_target(bad)
    assert np.array_equal(env.get_state(), before)


def test_relative_action_scale_and_absolute_targets():
    env = PushTEnv(obs_type="state", action_mode="relative")
    env.reset(options={"state": [100.0, 100.0, 400.0, 400.0, 0.0]})
    for _ in range(40):
        env.step(np.array([0.5, -0.25]))  # each step targets 50 px right, 25 px up of where it is
    absolute = PushTEnv(obs_type="state", action_mode="absolute")
    absolute.reset(options={"state": [100.0, 100.0, 400.0, 400.0, 0.0]})
    for _ in range(60):
        absolute.step(np.array([150.0, 80.0]))
    np.testing.assert_allclose(absolute.get_state()[:2], [150.0, 80.0], atol=1e-3)  # PD settles on the target
    assert env.get_state()[0] > 600  # and the kinematic agent is not stopped by the wall at x = 506


def test_reset_validation_changes_nothing():
    env = PushTEnv(obs_type="state")
    env.reset(seed=0)
    before = env.get_state()
    for options in ({"state": [1, 2, 3]}, {"state": [np.nan] * 5}, {"sim_state": [0] * 9},
                    {"goal_state": [0] * 4}, {"state": [0] * 5, "sim_state": [0] * 10}, {"start": [0] * 5}):
        with pytest.raises(ValueError):
            env.reset(options=options)
        assert np.array_equal(env.get_state(), before)


def test_reset_and_set_state_refuse_states_too_far_out():
    env = PushTEnv(obs_type="state")
    env.reset(seed=0)
    before = env.get_state()
    far = [2e9, 0.0, 256.0, 256.0, 0.0]
    for call in (lambda: env.reset(options={"state": far}), lambda: env.reset(options={"goal_state": far}),
                 lambda: env.reset(options={"sim_state": [*far, 0, 0, 0, 0, 1e10]}),
                 lambda: env.set_state([*far, 0, 0, 0, 0, 0])):
        with pytest.raises(ValueError, match="beyond"):
            call()
        assert np.array_equal(env.get_state(), before)
    obs, _ = env.reset(options={"state": [1e9, -1e9, 256.0, 256.0, 0.0]})  # the limit itself is accepted
    assert np.isfinite(obs).all()


@pytest.mark.parametrize("obs_type", ["pixels", "state"])
def test_a_failed_step_leaves_the_env_in_its_previous_state(monkeypatch, obs_type):
    # No contact in these steps (the block is clear of the agent and the walls), so a step after the
    # failed one must equal a twin's step bit for bit: nothing of the failed step remains.
    env, twin = PushTEnv(obs_type=obs_type), PushTEnv(obs_type=obs_type)
    for e in (env, twin):
        e.reset(options={"state": [60.0, 440.0, 250.0, 200.0, 0.3]})
        e.step(np.array([0.4, 0.2]))
    before, contacts = env.get_state(), env.world.n_contacts

    def broken(*args, **kwargs):
        raise RuntimeError("renderer broke")

    failing = "_observation" if obs_type == "state" else "renderer.frame"
    with monkeypatch.context() as m:
        m.setattr(env.renderer if failing == "renderer.frame" else env, failing.split(".")[-1], broken)
        with pytest.raises(RuntimeError, match="renderer broke"):
            env.step(np.array([0.5, -0.5]))
    assert np.array_equal(env.get_state(), before) and env.world.n_contacts == contacts
    # A physics result that is not finite: refused, and the bodies put back.
    with monkeypatch.context() as m:
        def overflowing(tx: float, ty: float) -> None:
            env.world.agent.position = (math.inf, 0.0)

        m.setattr(env.world, "step_to_target", overflowing)
        with pytest.raises(ValueError, match="non-finite"):
            env.step(np.array([0.5, -0.5]))
    assert np.array_equal(env.get_state(), before)
    a = env.step(np.array([0.5, -0.5]))
    b = twin.step(np.array([0.5, -0.5]))
    assert np.array_equal(env.get_state(), twin.get_state()) and np.array_equal(np.asarray(a[0]), np.asarray(b[0]))


def test_seven_dimensional_state_sets_agent_velocity_before_the_settling_step():
    env = PushTEnv(obs_type="state")
    env.reset(options={"state": [100.0, 100.0, 400.0, 400.0, 0.0, 30.0, -20.0]})
    np.testing.assert_allclose(env.get_state()[[0, 1, 5, 6]], [100.3, 99.8, 30.0, -20.0], atol=1e-9)


# --- goals and success -------------------------------------------------------------------------
def test_success_criterion_on_hand_made_states():
    goal = np.array([200.0, 150.0, 300.0, 300.0, 0.1])

    def check(state, pos, ang, success):
        p, a = goal_errors(np.asarray(state), goal)
        assert p == pytest.approx(pos, abs=1e-9) and a == pytest.approx(ang, abs=1e-9)
        assert bool(is_goal_reached(np.asarray(state), goal)) == success
        assert goal_errors_scalar(list(state), list(goal)) == (p, a)

    check(goal, 0.0, 0.0, True)
    # The agent's position counts: block exact, agent 25 px off -> failure; 15 px off -> success.
    check(goal + [25, 0, 0, 0, 0], 25.0, 0.0, False)
    check(goal + [0, 15, 0, 0, 0], 15.0, 0.0, True)
    # Agent and block each 15 px off: joint L2 = 21.2 px -> failure although each is < 20.
    check(goal + [15, 0, 15, 0, 0], math.hypot(15, 15), 0.0, False)
    check(goal + [12, 0, 0, 12, 0], math.hypot(12, 12), 0.0, True)
    # Angles wrap: 0.05 vs 2 pi - 0.05 are 0.1 apart; 0.2 vs -0.2 are 0.4 > pi / 9 apart.
    near_zero = np.array([0, 0, 0, 0, 0.05])
    assert goal_errors(near_zero, [0, 0, 0, 0, TWO_PI - 0.05])[1] == pytest.approx(0.1)
    assert is_goal_reached(near_zero, [0, 0, 0, 0, TWO_PI - 0.05])
    assert not is_goal_reached([0, 0, 0, 0, 0.2], [0, 0, 0, 0, -0.2])
    assert is_goal_reached([0, 0, 0, 0, TWO_PI + 0.1], [0, 0, 0, 0, -0.1])
    assert goal_errors([0, 0, 0, 0, 3 * TWO_PI + 1.0], [0, 0, 0, 0, 1.0])[1] == pytest.approx(0.0, abs=1e-12)
    # Just inside / outside the thresholds.
    assert is_goal_reached([0, 0, 0, 0, 0], [19.99, 0, 0, 0, math.pi / 9 - 1e-6])
    assert not is_goal_reached([0, 0, 0, 0, 0], [20.0, 0, 0, 0, 0])
    assert not is_goal_reached([0, 0, 0, 0, 0], [0, 0, 0, 0, math.pi / 9])
    # Vectorised over a batch, velocities ignored.
    batch = np.stack([goal, goal + [25, 0, 0, 0, 0]])
    assert is_goal_reached(np.c_[batch, np.ones((2, 2))], np.r_[goal, 5.0, 5.0]).tolist() == [True, False]


def test_env_success_with_goal_state():
    env = PushTEnv(obs_type="state")
    start = [100.0, 100.0, 300.0, 300.0, 0.0]  # angle 0: the legacy reset keeps the block where given
    for goal in ([100.0, 100.0, 300.0, 300.0, TWO_PI - 0.1], [100.0, 100.0, 300.0, 300.0, 0.05, 3.0, 4.0]):
        _, info = env.reset(options={"state": start, "goal_state": goal})
        assert info["is_success"] and info["pos_error"] == pytest.approx(0.0, abs=1e-9)
    # Positions exact but the block turned by pi/9 + 0.01: not a success.
    _, info = env.reset(options={"state": start, "goal_state": [100.0, 100.0, 300.0, 300.0, math.pi / 9 + 0.01]})
    assert not info["is_success"] and info["angle_error"] == pytest.approx(math.pi / 9 + 0.01)
    _, info = env.reset(options={"state": start, "goal_state": [125.0, 100.0, 300.0, 300.0, 0.0]})
    assert not info["is_success"] and info["pos_error"] == pytest.approx(25.0)
    # Walk the agent onto the goal: success terminates with reward 1.
    obs, reward, terminated, _, info = env.step(np.array([0.25, 0.0]))
    for _ in range(30):
        if terminated:
            break
        obs, reward, terminated, _, info = env.step(np.array([0.0, 0.0]))
    assert terminated and reward == 1.0 and info["is_success"] and info["pos_error"] < 20
    for key in ("pos_error", "angle_error", "is_success", "coverage", "n_contacts", "block_pose", "agent_pos"):
        assert key in info


def test_coverage_rule_without_goal_and_exact_values():
    env = PushTEnv(obs_type="state")
    # Angle set first (exact snapshot): the block lies exactly on the goal zone.
    _, info = env.reset(options={"sim_state": [50, 50, *GOAL_ZONE_POSE, 0, 0, 0, 0, 0]})
    assert info["coverage"] == pytest.approx(1.0, abs=1e-12) and info["is_success"]
    _, reward, terminated, _, info = env.step(np.zeros(2))
    assert terminated and reward == 1.0
    # The legacy reset of the same pose moves the block origin (rotation about the centre of gravity).
    _, info = env.reset(options={"state": [50, 50, *GOAL_ZONE_POSE]})
    assert info["coverage"] < 0.9 and not info["is_success"]
    _, info = env.reset(options={"sim_state": [50, 50, 60, 450, 0, 0, 0, 0, 0, 0]})
    assert info["coverage"] == 0.0 and not info["is_success"]
    assert goal_zone_coverage(GOAL_ZONE_POSE) == 1.0
    assert goal_zone_coverage((GOAL_ZONE_POSE[0], GOAL_ZONE_POSE[1], GOAL_ZONE_POSE[2] - TWO_PI)) == pytest.approx(1.0)
    # Analytic overlaps with an axis-aligned goal: shifting by 30 px along the crossbar leaves
    # 90 x 30 of crossbar overlap and no stem overlap; by 10 px, 110 x 30 + 20 x 90; shifting
    # 30 px up puts the block's stem on 30 x 30 of the goal's crossbar and 30 x 60 of its stem.
    goal = (256.0, 256.0, 0.0)
    assert goal_zone_coverage((286.0, 256.0, 0.0), goal) == pytest.approx(2700 / T_AREA, abs=1e-12)
    assert goal_zone_coverage((246.0, 256.0, 0.0), goal) == pytest.approx(5100 / T_AREA, abs=1e-12)
    assert goal_zone_coverage((256.0, 226.0, 0.0), goal) == pytest.approx((30 * 30 + 30 * 60) / T_AREA, abs=1e-12)


def _coverage_without_early_outs(pose, goal=GOAL_ZONE_POSE):
    return min(1.0, sum(_convex_overlap_area(b, g) for b in _t_boxes(*pose) for g in _t_boxes(*goal)) / T_AREA)


def test_coverage_early_outs_do_not_change_results():
    rng = np.random.default_rng(0)
    # Poses spread around the goal, many of them near the bounding-circle distance where the early-outs act.
    r = rng.uniform(0, 240, 3000)
    phi = rng.uniform(0, TWO_PI, 3000)
    poses = np.c_[256 + r * np.cos(phi), 256 + r * np.sin(phi), rng.uniform(-7, 7, 3000)]
    fast = np.array([goal_zone_coverage(tuple(p)) for p in poses])
    slow = np.array([_coverage_without_early_outs(tuple(p)) for p in poses])
    assert np.array_equal(fast, slow)
    assert 0.2 < np.mean(fast > 0) < 0.8 and fast.max() > 0.5
    # And against an independent estimate: rasterise both Ts on a fine grid.
    for pose in poses[fast > 0.05][:5]:
        grid = np.zeros((2048, 2048), np.uint8)
        for val, p in ((1, pose), (2, GOAL_ZONE_POSE)):
            layer = np.zeros_like(grid)
            cv2.fillPoly(layer, [np.round(q * 4 * 16).astype(np.int32) for q in t_polygons(*p)], 1, cv2.LINE_8, 4)
            grid += layer * val
        raster = (grid == 3).sum() / (grid >= 2).sum()
        assert goal_zone_coverage(tuple(pose)) == pytest.approx(raster, abs=0.01)
    # The box circumradii used by the early-out really bound the boxes.
    for ((cx, cy), radius), box in zip(_BOXES, _t_boxes(0.0, 0.0, 0.0)):
        assert max(math.hypot(x - cx, y - cy) for x, y in box) == pytest.approx(radius)


# --- rendering ---------------------------------------------------------------------------------
STATES = [np.array(s, dtype=np.float64) for s in (
    [150, 150, 320, 305, 0.5], [256, 120, 200, 330, 2.5], [400, 400, 260, 240, 0.8], [300, 256, 256, 256, 0.0])]


def _interior(mask, value, size):
    # Pixels whose 8 neighbours carry the same object id: anti-aliasing cannot reach them.
    return cv2.erode((mask == value).astype(np.uint8), np.ones((3, 3), np.uint8), borderValue=0) > 0


@pytest.mark.parametrize("size", [64, 96, 224])
def test_mask_agrees_with_drawn_pixels(size):
    r = PushTRenderer(size)
    palette = {
        R.MASK_GOAL_ZONE: [R.GOAL_ZONE_RGB],
        R.MASK_BLOCK: [R.BLOCK_FILL_RGB, R.BLOCK_EDGE_RGB],
        R.MASK_AGENT: [R.AGENT_RGB, R.AGENT_INNER_RGB],
    }
    checked = dict.fromkeys(palette, 0)
    for state in STATES:
        frame, mask = r.frame(state).astype(int), r.mask(state)
        assert mask.shape == (size, size) and mask.dtype == np.uint8
        for value, colours in palette.items():
            inside = _interior(mask, value, size)
            checked[value] += int(inside.sum())
            # Between the fill and the outline colours (anti-aliasing mixes them), nothing else.
            lo, hi = np.min(colours, axis=0) - 6, np.max(colours, axis=0) + 6
            pixels = frame[inside]
            assert np.all((pixels >= lo) & (pixels <= hi)), (value, state)
            if len(colours) == 1 and len(pixels):
                assert np.abs(pixels - colours[0]).max() <= 6
        # Background (walls included): white to wall grey, always grey.
        pixels = frame[_interior(mask, R.MASK_BACKGROUND, size)]
        assert len(pixels) > 0
        assert np.all(pixels.min(axis=1) >= min(R.WALL_RGB) - 2) and np.all(np.ptp(pixels, axis=1) <= 2)
        # Every pixel of the frame that has the agent's (or the block's) colour is labelled so.
        agentish = np.abs(frame - R.AGENT_INNER_RGB).max(axis=2) <= 3
        assert np.all(mask[agentish] == R.MASK_AGENT)
    assert min(checked.values()) >= 1, checked  # every object was checked somewhere


@pytest.mark.parametrize("size", [64, 96])
def test_renderer_leaves_out_bodies_far_away_or_not_finite(size):
    r = PushTRenderer(size)
    far = [1e6, 1e6, -1e6, 1e6, 0.0]  # both bodies far away: the static scene alone
    empty, empty_mask = r.frame(np.array(far)), r.mask(np.array(far))
    assert np.array_equal(empty, cv2.resize(r._background, (size, size), interpolation=cv2.INTER_AREA))
    assert set(np.unique(empty_mask)) == {R.MASK_BACKGROUND, R.MASK_GOAL_ZONE}
    visible = [150.0, 150.0, 320.0, 305.0, 0.5]
    both, both_mask = r.frame(np.array(visible)), r.mask(np.array(visible))
    block_only = np.array([*far[:2], *visible[2:]])
    agent_only = np.array([*visible[:2], *far[2:]])
    # Leaving one body out leaves the other as drawn with both (away from where they meet).
    kernel = np.ones((5, 5), np.uint8)
    for alone, other in ((block_only, R.MASK_AGENT), (agent_only, R.MASK_BLOCK)):
        away = cv2.dilate((both_mask == other).astype(np.uint8), kernel) == 0
        assert np.array_equal(r.frame(alone)[away], both[away]) and not np.array_equal(r.frame(alone), empty)
    for agent, block in (([3e10, -3e10], [1e300, 5.0, np.inf]), ([np.nan, np.inf], [-np.inf, np.nan, np.nan]),
                         ([-1e9, 1e12], [1e15, -1e15, 1e300])):
        state = np.array([*agent, *block])
        assert np.array_equal(r.frame(state), empty) and np.array_equal(r.mask(state), empty_mask)
        for alone, mixed in ((block_only, [*agent, *visible[2:]]), (agent_only, [*visible[:2], *block])):
            assert np.array_equal(r.frame(np.array(mixed)), r.frame(alone))
            assert np.array_equal(r.mask(np.array(mixed)), r.mask(alone))
    # Bodies whose pose lies just outside the frame still cover pixels and are still drawn.
    for state in ([-10.0, 256.0, *far[2:]], [*far[:2], 256.0, -110.0, 0.0], [*far[:2], 550.0, 256.0, 0.0]):
        assert not np.array_equal(r.frame(np.array(state)), empty), state
        assert not np.array_equal(r.mask(np.array(state)), empty_mask), state
    # Through the env: rendering any finite state works and touches nothing.
    env = PushTEnv(obs_type="pixels", render_size=size)
    env.reset(seed=0)
    before = env.get_state()
    assert np.array_equal(env.render_state([1e200, -1e200, 1e200, 1e200, 1e200]), empty)
    assert np.array_equal(env.get_state(), before)


def test_render_colours_target_and_render_state_leaves_env_alone():
    env = PushTEnv(obs_type="state", render_size=224)
    env.reset(options={"sim_state": [100, 100, 330, 300, 0.0, 0, 0, 0, 0, 0]})
    before = env.get_state()
    img = env.render_state([400, 400, 150, 200, 1.0])
    assert np.array_equal(env.get_state(), before)
    s = 224 / 512
    px = lambda x, y: img[int(y * s), int(x * s)].tolist()  # noqa: E731
    assert px(400, 400) == list(R.AGENT_INNER_RGB)           # agent centre: the reference's lighter disc
    assert np.abs(np.array(px(400 + 13.5, 400)) - R.AGENT_RGB).max() <= 4   # its 4 px ring
    cx, cy = t_polygons(150, 200, 1.0)[1].mean(axis=0)
    assert px(cx, cy) == list(R.BLOCK_FILL_RGB)              # inside the stem
    gx, gy = t_polygons(*GOAL_ZONE_POSE)[1].mean(axis=0)
    assert px(gx, gy) == list(R.GOAL_ZONE_RGB)
    assert px(30, 470) == list(R.BACKGROUND_RGB)
    assert px(5, 256) == list(R.WALL_RGB)
    plain = PushTEnv(obs_type="state", render_size=96, with_target=False).render_state([400, 400, 150, 200, 1.0])
    green = (np.abs(plain.astype(int) - R.GOAL_ZONE_RGB).max(axis=2) <= 10).sum()
    assert green == 0
    # Smooth edges: the 64 px frame has intermediate colours along the block's outline.
    small = PushTRenderer(64).frame(STATES[0]).reshape(-1, 3)
    assert len(np.unique(small, axis=0)) > 30
    # render_mask defaults to the current state and agrees with the renderer.
    assert np.array_equal(env.render_mask(), env.renderer.mask(env.world.observation_state()))
