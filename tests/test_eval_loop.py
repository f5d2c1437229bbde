"""The evaluation loop: lower bounds, the oracle, and that planning never sees the simulator."""

from __future__ import annotations

import gc

import numpy as np
import pytest

from envs import PushTEnv
from wag_plan.evaluation.agents.baselines import NoopAgent
from wag_plan.evaluation.config import PlannerConfig, ProtocolConfig
from wag_plan.evaluation.episodes import build_episodes, export_bundle, load_bundle, observation_state
from wag_plan.evaluation.loop import run_seed
from wag_plan.evaluation.agents.oracle import OracleAgent, SimulatorPool
from wag_plan.evaluation.config import OracleCostConfig
from wag_plan.evaluation.agents.planning import make_planner
from wag_plan.evaluation.protocol import PlanningLeakError, PlanRequest, PrivilegedPlanRequest
from helpers_scripted_push import ScriptedPushConfig, write_scripted_dataset

PROTOCOL = ProtocolConfig()


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    data = write_scripted_dataset(tmp_path_factory.mktemp("data"),
                                  ScriptedPushConfig(n_train_episodes=1, n_val_episodes=3, episode_length=60))
    path = tmp_path_factory.mktemp("ckpt") / "episodes.npz"
    export_bundle(data, path)
    return load_bundle(path)


def _moves(e) -> tuple[float, float, float]:
    """(agent displacement, block displacement, block turn) from start to goal."""
    s = observation_state(e.start_sim)
    return (float(np.linalg.norm(e.goal_state[:2] - s[:2])), float(np.linalg.norm(e.goal_state[2:4] - s[2:4])),
            float(abs(e.goal_state[4] - s[4])))


@pytest.fixture(scope="module")
def easy_episodes(bundle):
    """Goals where only the agent moved, 30-110 px: a perfect model must reach them."""
    eps = build_episodes(bundle, 0, 40, PROTOCOL.goal_offset)
    easy = [e for e in eps if 30 < _moves(e)[0] < 110 and _moves(e)[1] < 2 and _moves(e)[2] < 0.01]
    assert len(easy) >= 3
    return easy[:3]


class SpyAgent:
    """Records what the loop hands to a (non-privileged) agent; plans nothing."""

    name, privileged, observes_state = "spy", False, False

    def __init__(self) -> None:
        self.requests: list[PlanRequest] = []

    def reset(self, seed: int) -> None:
        pass

    def plan(self, request: PlanRequest, plan_index: int) -> np.ndarray:
        self.requests.append(request)
        return np.zeros((request.n, PROTOCOL.steps_per_plan, 2))


class CheatingAgent(SpyAgent):
    """Digs the live envs out of the garbage collector and reads the simulator while planning."""

    def __init__(self, read) -> None:
        super().__init__()
        self.read = read

    def plan(self, request: PlanRequest, plan_index: int) -> np.ndarray:
        envs = [o for o in gc.get_objects() if type(o) is PushTEnv]
        assert envs
        for env in envs:
            self.read(env)
        return super().plan(request, plan_index)


def test_noop_fails_non_trivial_episodes(bundle):
    eps = build_episodes(bundle, 1, 12, PROTOCOL.goal_offset)
    out = run_seed(eps, NoopAgent(PROTOCOL), PROTOCOL, bundle.render_size)
    far = [tr for e, tr in zip(eps, out.traces) if _moves(e)[0] + _moves(e)[1] > 40]
    assert len(far) >= 5
    assert all(tr.success_step is None for tr in far)
    assert all(len(tr.actions) == PROTOCOL.budget_steps for tr in far)  # the full budget, then stop
    assert len(out.plan_seconds) == PROTOCOL.n_plans == 2


def test_oracle_reaches_easy_goals(bundle, easy_episodes):
    m, s = bundle.meta["action_rel_mean"], bundle.meta["action_rel_std"]
    budget = PlannerConfig(num_samples=60, num_elites=6, iterations=4)
    oracle = OracleAgent(lambda seed: make_planner("cem", budget, seed), PROTOCOL, m, s)
    out = run_seed(easy_episodes, oracle, PROTOCOL, bundle.render_size)
    assert sum(tr.success_step is not None for tr in out.traces) >= 2
    noop = run_seed(easy_episodes, NoopAgent(PROTOCOL), PROTOCOL, bundle.render_size)
    assert all(tr.success_step is None for tr in noop.traces)


def test_simulator_costs_do_not_depend_on_the_worker_split(bundle, easy_episodes):
    rng = np.random.default_rng(0)
    snaps = np.stack([e.start_sim for e in easy_episodes])
    goals = np.stack([e.goal_state for e in easy_episodes])
    actions = rng.normal(0, 0.1, size=(3, 4, 6, 2))
    one = SimulatorPool(1).costs(snaps, goals, actions, OracleCostConfig())
    pool = SimulatorPool(2)
    try:
        two = pool.costs(snaps, goals, actions, OracleCostConfig())
    finally:
        pool.close()
    np.testing.assert_array_equal(one, two)


def test_planner_gets_observations_only(bundle):
    eps = build_episodes(bundle, 0, 4, PROTOCOL.goal_offset)
    spy = SpyAgent()
    run_seed(eps, spy, PROTOCOL, bundle.render_size)
    assert len(spy.requests) == 2
    for req in spy.requests:
        assert type(req) is PlanRequest  # not the privileged kind
        assert req.history_state is None and req.goal_state is None
        assert not hasattr(req, "sim_state")
        for name, value in vars(req).items():
            assert value is None or isinstance(value, np.ndarray), name
        assert req.history_pixels.shape == (4, 3, 64, 64, 3) and req.history_pixels.dtype == np.uint8
        assert req.history_actions.shape == (4, 2, 5, 2)
    first, second = spy.requests
    # Episode start: the start frame repeated and zero actions; then a real history.
    assert np.all(first.history_pixels == first.history_pixels[:, -1:]) and not first.history_actions.any()
    assert first.steps_left.tolist() == [50] * 4 and second.steps_left.tolist() == [25] * 4


@pytest.mark.parametrize("read", [lambda env: env.get_state(), lambda env: env.goal_state[0],
                                  lambda env: env.world.block.position, lambda env: env.step(np.zeros(2))])
def test_reading_the_simulator_while_planning_is_caught(bundle, read):
    eps = build_episodes(bundle, 0, 2, PROTOCOL.goal_offset)
    with pytest.raises(PlanningLeakError):
        run_seed(eps, CheatingAgent(read), PROTOCOL, bundle.render_size)


def test_requests_refuse_anything_but_arrays(bundle):
    eps = build_episodes(bundle, 0, 1, PROTOCOL.goal_offset)
    spy = SpyAgent()
    run_seed(eps, spy, PROTOCOL, bundle.render_size)
    fields = vars(spy.requests[0])
    with pytest.raises(TypeError):
        PlanRequest(**{**fields, "goal_pixels": PushTEnv()})
    with pytest.raises(TypeError):
        PrivilegedPlanRequest(**fields, sim_state=None, true_goal_state=None)


def test_failure_classes_from_observed_states():
    from wag_plan.evaluation.report.summary import failure_class

    goal = np.array([100.0, 100.0, 300.0, 300.0, 1.0, 0.0, 0.0])
    start = np.array([50.0, 50.0, 250.0, 250.0, 0.5, 0.0, 0.0])

    def run(final, middle=None):
        return np.stack([start, start if middle is None else middle, final])

    assert failure_class(run(goal), goal, success=True) == "success"
    assert failure_class(run(start + [30, 0, 0.4, 0, 0.01, 0, 0]), goal, False) == "block never moved"
    block_there = np.array([10.0, 10.0, 305.0, 300.0, 1.1, 0.0, 0.0])
    assert failure_class(run(block_there), goal, False) == "block placed, agent off"
    agent_there = np.array([105.0, 100.0, 260.0, 250.0, 0.5, 0.0, 0.0])
    assert failure_class(run(agent_there), goal, False) == "agent placed, block off"
    both_near = np.array([114.0, 100.0, 314.0, 300.0, 1.0, 0.0, 0.0])  # 14 px each
    assert failure_class(run(np.array([115.0, 100.0, 315.0, 300.0, 1.0, 0, 0])), goal, False) == \
        "both near, joint error too big"
    assert failure_class(run(both_near + [0, 0, 0, 0, 1.0, 0, 0]), goal, False) == "agent placed, block off"
    # A block pushed away and back still "moved": the whole trajectory counts, not only its end.
    pushed_back = run(start, middle=start + [0, 0, 40.0, 0, 0, 0, 0])
    assert failure_class(pushed_back, goal, False) == "both off"


def test_closed_loop_replans_every_block(bundle):
    closed = ProtocolConfig(execute_blocks=1)
    assert closed.steps_executed == 5 and closed.n_plans == 10 and closed.steps_per_plan == 25
    eps = build_episodes(bundle, 1, 3, PROTOCOL.goal_offset)
    spy = SpyAgent()
    out = run_seed(eps, spy, closed, bundle.render_size)
    assert len(out.plan_seconds) == 10
    assert [int(r.steps_left[0]) for r in spy.requests] == list(range(50, 0, -5))
    assert all(len(p) == 5 for tr in out.traces for p in tr.plans)
    for bad in (0, 6):
        with pytest.raises(ValueError, match="execute_blocks"):
            ProtocolConfig(execute_blocks=bad)


def test_the_best_step_cost_is_the_minimum_over_the_simulated_steps(bundle, easy_episodes):
    from wag_plan.evaluation.agents.simulate import rollout_costs, rollout_states

    rng = np.random.default_rng(1)
    snaps = np.stack([e.start_sim for e in easy_episodes])
    goals = np.stack([e.goal_state for e in easy_episodes])
    actions = rng.normal(0, 0.2, size=(3, 4, 6, 2))
    last = rollout_costs(snaps, goals, actions, 20.0, 0.35)
    best = rollout_costs(snaps, goals, actions, 20.0, 0.35, over="min")
    states = rollout_states(snaps, actions)  # (3, 4, 6, 5)
    from wag_plan.evaluation.world_model.costs import state_cost

    per_step = state_cost(states, goals[:, None, None], OracleCostConfig(20.0, 0.35))
    np.testing.assert_allclose(last, per_step[..., -1])
    np.testing.assert_allclose(best, per_step.min(axis=-1))
    assert (best <= last).all() and (best < last).any()


def test_the_oracle_starts_from_an_agent_that_sees_observations_only(bundle, easy_episodes):
    m, s = bundle.meta["action_rel_mean"], bundle.meta["action_rel_std"]
    budget = PlannerConfig(num_samples=8, num_elites=2, iterations=1)
    spy = SpyAgent()
    oracle = OracleAgent(lambda seed: make_planner("cem", budget, seed), PROTOCOL, m, s, start_from=spy)
    run_seed(easy_episodes, oracle, PROTOCOL, bundle.render_size)
    assert spy.requests and all(type(r) is PlanRequest for r in spy.requests)


class LengthSpyPool(SimulatorPool):
    """Records the number of env steps of every simulated candidate batch, per problem."""

    def __init__(self) -> None:
        super().__init__(1)
        self.lengths: dict[bytes, set[int]] = {}

    def costs(self, snapshots, goals, actions_rel, cost):
        for snapshot in snapshots:
            self.lengths.setdefault(snapshot.tobytes(), set()).add(actions_rel.shape[2])
        return super().costs(snapshots, goals, actions_rel, cost)


def test_the_oracle_within_budget_simulates_only_the_steps_left(bundle, easy_episodes):
    import dataclasses

    class PrivilegedSpy(SpyAgent):
        privileged = True

    spy = PrivilegedSpy()
    run_seed(easy_episodes, spy, PROTOCOL, bundle.render_size)
    request = dataclasses.replace(spy.requests[0], steps_left=np.array([50, 10, 3], dtype=np.int64))
    m, s = bundle.meta["action_rel_mean"], bundle.meta["action_rel_std"]
    budget = PlannerConfig(num_samples=8, num_elites=2, iterations=2)
    keys = [snapshot.tobytes() for snapshot in np.asarray(request.sim_state, dtype=np.float64)]
    for within, expected in ((False, [25, 25, 25]), (True, [25, 10, 3])):
        oracle = OracleAgent(lambda seed: make_planner("cem", budget, seed), PROTOCOL, m, s,
                             cost=OracleCostConfig(within_budget=within))
        oracle.pool = LengthSpyPool()
        assert oracle.plan(request, 0).shape == (3, 25, 2)
        assert [oracle.pool.lengths[k] for k in keys] == [{n} for n in expected]


# --- actions outside the env's action space ------------------------------------------------------
class OutOfSpaceAgent(SpyAgent):
    """Sends a constant action per episode: outside Box(-1, 1) for even problem ids, inside for odd."""

    OUTSIDE, INSIDE = np.array([3.0, -0.2]), np.array([0.2, -0.1])

    def plan(self, request: PlanRequest, plan_index: int) -> np.ndarray:
        self.requests.append(request)
        rows = [self.OUTSIDE if pid % 2 == 0 else self.INSIDE for pid in request.problem_ids]
        return np.repeat(np.stack(rows)[:, None], PROTOCOL.steps_per_plan, axis=1)


def test_executed_actions_are_clipped_counted_and_given_to_the_next_plan(bundle, tmp_path):
    from wag_plan.evaluation.report.summary import format_table, overall_summary, seed_summary
    from wag_plan.evaluation.report.store import ResultStore

    eps = build_episodes(bundle, 2, 4, PROTOCOL.goal_offset)
    agent = OutOfSpaceAgent()
    out = run_seed(eps, agent, PROTOCOL, bundle.render_size)
    executed_outside = np.float32([1.0, -0.2])  # what the env executes for [3.0, -0.2]
    for i, tr in enumerate(out.traces):
        sent, executed = (agent.OUTSIDE, executed_outside) if i % 2 == 0 else (agent.INSIDE, agent.INSIDE)
        assert len(tr.actions) == PROTOCOL.budget_steps
        np.testing.assert_array_equal(np.stack(tr.actions), np.tile(np.float32(executed), (len(tr.actions), 1)))
        np.testing.assert_array_equal(tr.plans[0][0], np.float32(sent))  # the plan as the agent returned it
        assert tr.actions_outside_space == (len(tr.actions) if i % 2 == 0 else 0)
    # The second plan's history holds the executed actions, not the ones sent.
    history = agent.requests[1].history_actions  # (n, T_h - 1, f, 2)
    np.testing.assert_array_equal(history[0], np.broadcast_to(executed_outside, history[0].shape))
    np.testing.assert_array_equal(history[1], np.broadcast_to(np.float32(agent.INSIDE), history[1].shape))
    # The clipped episode is the one an in-space [1.0, -0.2] agent drives.
    env = PushTEnv(obs_type="state")
    env.reset(options={"sim_state": eps[0].start_sim})
    for _ in range(PROTOCOL.budget_steps):
        env.step(np.array([1.0, -0.2]))
    np.testing.assert_array_equal(out.traces[0].state[-1], env.world.observation_state().astype(np.float32))

    result = seed_summary(2, out)
    assert [r["actions_outside_space"] for r in result["records"]] == [50, 0, 50, 0]
    assert result["actions_outside_space"] == 100
    store = ResultStore(tmp_path, {"model": "none", "planner": "out-of-space"})
    store.save_seed(2, result)
    header = {"model": "none", "planner": "out-of-space", "planner_budget": "none"}
    summary = overall_summary([store.load_seed(2)], header, 1.0)
    saved = __import__("json").loads(store.save_results(summary).read_text())
    assert saved["actions_outside_space"] == 100 and saved["seeds"][0]["actions_outside_space"] == 100
    assert "outside the action space Box(-1, 1) (clipped by the env): 100" in format_table(summary)
    assert sum(c["episodes"] for c in saved["by_difficulty"].values()) == 4
    assert "by goal difficulty: block < 20 px" in format_table(summary)


def test_simulated_rollouts_clip_as_the_env_does(easy_episodes):
    from wag_plan.evaluation.agents.simulate import rollout_states

    snaps = np.stack([e.start_sim for e in easy_episodes[:1]])
    sent = np.tile(np.array([4.0, -0.3]), (1, 1, 6, 1))  # (P, N, T, 2), outside Box(-1, 1)
    clipped = np.tile(np.array([1.0, -0.3]), (1, 1, 6, 1))
    env = PushTEnv(obs_type="state")
    env.reset(options={"sim_state": snaps[0]})
    for a in sent[0, 0]:
        env.step(a)
    np.testing.assert_array_equal(rollout_states(snaps, sent), rollout_states(snaps, clipped))
    np.testing.assert_array_equal(rollout_states(snaps, sent)[0, 0, -1], env.get_state()[:5])


class ActionSpyPool(SimulatorPool):
    """Records the largest |relative action| of the candidates the oracle simulates."""

    def __init__(self) -> None:
        super().__init__(1)
        self.largest = 0.0

    def costs(self, snapshots, goals, actions_rel, cost):
        self.largest = max(self.largest, float(np.abs(actions_rel).max()))
        return super().costs(snapshots, goals, actions_rel, cost)


def test_the_oracle_searches_inside_the_action_space(bundle, easy_episodes):
    # A wide search (std 8 in z units: ~1.3 in relative actions) would sample far outside Box(-1, 1);
    # bounded, its candidates reach the faces but never pass them, and the env executes the plan as is.
    m, s = bundle.meta["action_rel_mean"], bundle.meta["action_rel_std"]
    budget = PlannerConfig(num_samples=16, num_elites=4, iterations=2, init_std=8.0)
    oracle = OracleAgent(lambda seed: make_planner("cem", budget, seed), PROTOCOL, m, s)
    oracle.pool = ActionSpyPool()
    out = run_seed(easy_episodes[:2], oracle, PROTOCOL, bundle.render_size)
    assert 1.0 - 1e-6 < oracle.pool.largest <= 1.0 + 1e-6
    assert all(np.abs(p).max() <= 1.0 for tr in out.traces for p in tr.plans)
    assert sum(tr.actions_outside_space for tr in out.traces) == 0
