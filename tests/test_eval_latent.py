"""The latent planning agent, against a hand-written world-model TEST DOUBLE."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from wag_plan.evaluation.agents.latent import LatentPlanningAgent
from wag_plan.evaluation.config import PlannerConfig, ProtocolConfig, RuntimeConfig
from wag_plan.evaluation.world_model.costs import LatentCost
from wag_plan.evaluation.episodes import build_episodes, export_bundle, load_bundle
from wag_plan.evaluation.loop import run_seed
from wag_plan.evaluation.agents.planning import make_planner
from wag_plan.evaluation.protocol import LatentState
from helpers_scripted_push import ScriptedPushConfig, write_scripted_dataset
from helpers_eval import KinematicStubModel

PROTOCOL = ProtocolConfig()


class StateSpy:
    name, privileged, observes_state = "spy", False, True

    def __init__(self) -> None:
        self.requests = []

    def reset(self, seed: int) -> None:
        pass

    def plan(self, request, plan_index):
        self.requests.append(request)
        return np.zeros((request.n, PROTOCOL.steps_per_plan, 2))


@pytest.fixture(scope="module")
def request_with_state(tmp_path_factory):
    data = write_scripted_dataset(tmp_path_factory.mktemp("data"),
                                  ScriptedPushConfig(n_train_episodes=1, n_val_episodes=2, episode_length=50))
    path = tmp_path_factory.mktemp("ckpt") / "episodes.npz"
    export_bundle(data, path)
    bundle = load_bundle(path)
    spy = StateSpy()
    run_seed(build_episodes(bundle, 0, 6, PROTOCOL.goal_offset), spy, PROTOCOL, bundle.render_size)
    return spy.requests[1]  # a full, real history


def _agent(model, chunk=None, budget=PlannerConfig(num_samples=200, num_elites=20, iterations=8)):
    return LatentPlanningAgent(model, lambda seed: make_planner("cem", budget, seed), LatentCost(), PROTOCOL,
                               RuntimeConfig(rollout_chunk=chunk))


def test_latent_cem_steers_the_model_to_the_goal(request_with_state):
    req = request_with_state
    assert req.history_state is not None  # state observations only for observes_state agents
    model = KinematicStubModel()
    actions = _agent(model).plan(req, 0)
    assert actions.shape == (req.n, 25, 2)
    # In the stub's dynamics the agent ends at start + 100 * sum(actions): the plan must land near the goal.
    predicted_end = req.history_state[:, -1, :2] + 100 * actions.sum(axis=1)
    err = np.linalg.norm(predicted_end - req.goal_state[:, :2], axis=1)
    start_err = np.linalg.norm(req.history_state[:, -1, :2] - req.goal_state[:, :2], axis=1)
    assert np.all(err < np.maximum(10.0, 0.2 * start_err))
    # On CPU the default scores each problem's 200 candidates in one call, its history shared
    # (the planner also scores its returned mean, N = 1).
    assert set(model.rollout_calls) <= {1, 200} and 200 in model.rollout_calls


def test_chunked_rollouts_give_the_same_plan(request_with_state):
    small, big, per_problem = KinematicStubModel(), KinematicStubModel(), KinematicStubModel()
    a = _agent(small, chunk=7).plan(request_with_state, 1)
    b = _agent(big, chunk=100_000).plan(request_with_state, 1)
    c = _agent(per_problem, chunk=None).plan(request_with_state, 1)
    np.testing.assert_allclose(a, b, atol=1e-6)
    np.testing.assert_allclose(a, c, atol=1e-6)
    assert max(small.rollout_calls) == 7
    assert max(big.rollout_calls) == request_with_state.n * 200  # all episodes' candidates in one call


def test_latent_cost_is_last_step_mse():
    from wag_plan.evaluation.config import LatentCostConfig

    pred = LatentState(torch.ones(2, 4, 8), torch.zeros(2, 4))
    goal = LatentState(torch.zeros(2, 4, 8), torch.full((2, 4), 2.0))
    cost = LatentCost(LatentCostConfig(slot_weight=1.0, proprio_weight=0.5))(pred, goal)
    torch.testing.assert_close(cost, torch.full((2,), 1.0 + 0.5 * 4.0))


def test_per_slot_weights_weigh_each_slots_mse_and_uniform_ones_give_the_plain_mse():
    from wag_plan.evaluation.config import LatentCostConfig

    # Slot s is off by s + 1 in every feature: per-slot MSEs 1, 4, 9, 16.
    pred = LatentState(torch.arange(1.0, 5.0)[None, :, None].expand(3, 4, 8).clone(), torch.zeros(3, 4))
    goal = LatentState(torch.zeros(3, 4, 8), torch.zeros(3, 4))
    moving_only = LatentCost(LatentCostConfig(slot_weights=(0, 0, 1, 1)))(pred, goal)
    torch.testing.assert_close(moving_only, torch.full((3,), (9.0 + 16.0) / 4))
    uniform = LatentCost(LatentCostConfig(slot_weights=(1, 1, 1, 1)))(pred, goal)
    torch.testing.assert_close(uniform, LatentCost()(pred, goal))
    with pytest.raises(ValueError, match="3 weights but the model has 4 slots"):
        LatentCost(LatentCostConfig(slot_weights=(1, 1, 1)))(pred, goal)
    assert LatentCostConfig(slot_weights=[0, 0, 1, 1]).slot_weights == (0.0, 0.0, 1.0, 1.0)  # as argparse gives it
    for bad in ((), (0, 0, 0, 0), (1, -1, 1, 1)):
        with pytest.raises(ValueError, match="slot_weights"):
            LatentCostConfig(slot_weights=bad)


def test_the_adapter_hands_the_predictor_normalised_slots_and_decodes_raw_ones():
    from wag_plan.encoders import StateEncoder
    from wag_plan.evaluation.world_model.latent_model import EncoderPredictorModel
    from wag_plan.model import NormStats, WagConfig, build_predictor

    encoder = StateEncoder()
    stats = NormStats((0.0,) * 10, (1.0,) * 10, (0.0,) * 4, (1.0,) * 4,
                      slot_mean=tuple(np.linspace(-1, 1, 4 * 128)), slot_std=0.25)
    model = EncoderPredictorModel(encoder, build_predictor(WagConfig(mlp_width=16)).eval(), stats,
                                  torch.device("cpu"))
    rng = np.random.default_rng(0)
    state = np.concatenate([rng.uniform(100, 400, (2, 3, 4)), rng.uniform(0, 6, (2, 3, 1)),
                            np.zeros((2, 3, 2))], axis=-1).astype(np.float32)
    pixels = np.zeros((2, 3, 64, 64, 3), dtype=np.uint8)
    latent = model.encode(pixels, state[..., [0, 1, 5, 6]], state)
    raw = encoder.encode(pixels=pixels.reshape(6, 64, 64, 3), state=state.reshape(6, 7)).reshape(2, 3, 4, 128)
    expected = (raw - torch.tensor(stats.slot_mean, dtype=torch.float32).reshape(4, 128)) / 0.25
    torch.testing.assert_close(latent.slots, expected)
    torch.testing.assert_close(stats.denormalize_slots(latent.slots), raw, atol=1e-5, rtol=1e-5)


def test_latent_cost_of_a_rollout_reads_the_last_or_the_best_step():
    from wag_plan.evaluation.config import LatentCostConfig

    # Three predicted steps; the middle one is at the goal.
    slots = torch.stack([torch.full((2, 4, 8), v) for v in (2.0, 0.0, 1.0)], dim=1)  # (2, 3, 4, 8)
    pred = LatentState(slots, torch.zeros(2, 3, 4))
    goal = LatentState(torch.zeros(1, 4, 8), torch.zeros(1, 4))
    torch.testing.assert_close(LatentCost().of_rollout(pred, goal), torch.full((2,), 1.0))
    torch.testing.assert_close(LatentCost(LatentCostConfig(cost_over="min")).of_rollout(pred, goal), torch.zeros(2))
    with pytest.raises(ValueError, match="cost_over"):
        LatentCostConfig(cost_over="mean")


def test_the_proposal_trust_region_adds_the_weighted_distance_from_the_proposal():
    from wag_plan.evaluation.agents.latent import _near_proposal
    from wag_plan.evaluation.config import LatentCostConfig

    proposal = torch.randn(2, 5, 10, generator=torch.Generator().manual_seed(0))

    def base(actions):
        return actions.sum(dim=(-2, -1))

    cost = _near_proposal(base, proposal, weight=3.0)
    candidates = torch.stack([proposal, proposal + 1.0], dim=1)  # (2, 2, 5, 10)
    torch.testing.assert_close(cost(candidates), base(candidates) + torch.tensor([[0.0, 3.0], [0.0, 3.0]]))
    with pytest.raises(ValueError, match="proposal_weight"):
        LatentCostConfig(proposal_weight=-1.0)


class FinalOnlySpy(KinematicStubModel):
    """The stub, recording the ``final_only`` hint of every rollout call."""

    def __init__(self) -> None:
        super().__init__()
        self.final_only: set[bool] = set()

    def rollout(self, history, history_actions, candidates, final_only=False):
        self.final_only.add(final_only)
        return super().rollout(history, history_actions, candidates, final_only)


def test_the_agent_asks_only_for_the_steps_its_cost_reads(request_with_state):
    from wag_plan.evaluation.config import LatentCostConfig

    budget = PlannerConfig(num_samples=20, num_elites=4, iterations=2)
    last, best = FinalOnlySpy(), FinalOnlySpy()
    _agent(last, budget=budget).plan(request_with_state, 1)
    LatentPlanningAgent(best, lambda seed: make_planner("cem", budget, seed),
                        LatentCost(LatentCostConfig(cost_over="min")), PROTOCOL, RuntimeConfig()).plan(request_with_state, 1)
    assert last.final_only == {True} and best.final_only == {False}


def test_the_adapter_returns_the_final_frame_of_the_full_rollout():
    from wag_plan.encoders import StateEncoder
    from wag_plan.evaluation.world_model.latent_model import EncoderPredictorModel
    from wag_plan.model import NormStats, WagConfig, build_predictor

    torch.manual_seed(0)
    stats = NormStats((0.0,) * 10, (1.0,) * 10, (0.0,) * 4, (1.0,) * 4)
    model = EncoderPredictorModel(StateEncoder(), build_predictor(WagConfig(pred_len=5)).eval(), stats,
                                  torch.device("cpu"))
    history = LatentState(torch.randn(1, 3, 4, 128), torch.randn(1, 3, 4))
    actions, candidates = torch.randn(1, 2, 10), torch.randn(16, 5, 10)
    with torch.inference_mode():
        full = model.rollout(history, actions, candidates)
        final = model.rollout(history, actions, candidates, final_only=True)
    assert final.slots.shape == (16, 1, 4, 128)
    torch.testing.assert_close(final.slots, full.slots[:, -1:])
    torch.testing.assert_close(final.proprio, full.proprio[:, -1:])


def test_the_mppi_temperature_reaches_mppi_and_only_mppi_records_it():
    from wag_plan.evaluation.config import PlannerConfig, budget_from_flags

    budget = budget_from_flags("wag", "mppi", None, None, None, None, mppi_temperature=0.01)
    assert budget is not None and budget.mppi_temperature == 0.01
    assert make_planner("mppi", budget, 0).temperature == 0.01
    assert make_planner("mppi", PlannerConfig(), 0).temperature == 1.0  # the library's own default
    assert budget.settings_of("mppi")["mppi_temperature"] == 0.01
    assert "mppi_temperature" not in budget.settings_of("cem")  # CEM runs keep their fingerprint
    with pytest.raises(ValueError, match="mppi_temperature"):
        PlannerConfig(mppi_temperature=0.0)


def test_a_cost_within_budget_reads_only_the_leading_steps():
    from wag_plan.evaluation.config import LatentCostConfig
    from wag_plan.evaluation.world_model.costs import blocks_in_budget

    slots = torch.stack([torch.full((2, 4, 8), v) for v in (2.0, 0.0, 1.0)], dim=1)  # step costs 4, 0, 1
    pred = LatentState(slots, torch.zeros(2, 3, 4))
    goal = LatentState(torch.zeros(1, 4, 8), torch.zeros(1, 4))
    best = LatentCost(LatentCostConfig(cost_over="min"))
    torch.testing.assert_close(best.of_rollout(pred, goal, torch.tensor([1, 3])), torch.tensor([4.0, 0.0]))
    torch.testing.assert_close(LatentCost().of_rollout(pred, goal, torch.tensor([2, 1])), torch.tensor([0.0, 4.0]))
    np.testing.assert_array_equal(blocks_in_budget(np.array([50, 25, 10, 3, 0]), 5, 5), [5, 5, 2, 1, 1])


def test_within_budget_plans_reach_the_goal_in_the_steps_left(request_with_state):
    """Ten env steps left: scored on all 5 blocks the plan spreads its motion over 25 steps, so
    what the episode still executes (2 blocks) stops short; scored within the budget it arrives."""
    import dataclasses

    from wag_plan.evaluation.config import LatentCostConfig

    req = dataclasses.replace(request_with_state, steps_left=np.full(request_with_state.n, 10, dtype=np.int64))
    start, target = req.history_state[:, -1, :2], req.goal_state[:, :2]
    far = np.linalg.norm(target - start, axis=1) > 30
    assert far.sum() >= 2

    def error_after_two_blocks(within: bool, chunk: int | None) -> np.ndarray:
        agent = LatentPlanningAgent(KinematicStubModel(), lambda seed: make_planner("cem", PlannerConfig(
            num_samples=200, num_elites=20, iterations=8), seed), LatentCost(LatentCostConfig(within_budget=within)),
            PROTOCOL, RuntimeConfig(rollout_chunk=chunk))
        actions = agent.plan(req, 1)
        return np.linalg.norm(start + 100 * actions[:, :10].sum(axis=1) - target, axis=1)[far]

    whole, within = error_after_two_blocks(False, None), error_after_two_blocks(True, None)
    assert np.all(within < 0.5 * whole)
    np.testing.assert_allclose(error_after_two_blocks(True, 7), within, atol=1e-4)  # chunked: the same plans


# --- the search inside the env's action space ----------------------------------------------------
class CandidateSpy(KinematicStubModel):
    """Records the largest |relative action| among the candidates the planner has rolled out."""

    largest = 0.0

    def rollout(self, history, history_actions, candidates, final_only=False):
        raw = self.denormalize_actions(candidates)
        self.largest = max(self.largest, float(np.abs(raw).max()))
        return super().rollout(history, history_actions, candidates, final_only)


@pytest.mark.parametrize("planner", ["cem", "icem", "mppi", "shooting"])
def test_the_latent_search_stays_inside_the_env_action_space(request_with_state, planner):
    # std 10 in z units (2 in relative actions): unbounded, candidates would reach |a| ~ 6. Bounded,
    # they reach the faces of Box(-1, 1) and stop there, and the plan is executed unclipped.
    model = CandidateSpy()
    budget = PlannerConfig(num_samples=40, num_elites=4, iterations=2, init_std=10.0)
    agent = LatentPlanningAgent(model, lambda seed: make_planner(planner, budget, seed), LatentCost(), PROTOCOL)
    actions = agent.plan(request_with_state, 0)
    assert 1.0 - 1e-5 < model.largest <= 1.0 + 1e-5
    assert np.abs(actions).max() <= 1.0
    low, high = agent.action_bounds.low, agent.action_bounds.high  # (2 f,) z units of -1 and +1
    np.testing.assert_allclose(model.denormalize_actions(torch.stack([low, high]).float()).reshape(2, -1),
                               [[-1.0] * 10, [1.0] * 10], atol=1e-6)


def test_bounded_planners_search_as_before_inside_the_box():
    """bounded() gives each planner the box, keeps a planner's own bounds, and changes nothing for
    a search that never reaches the box."""
    from planners import ActionBounds
    from wag_plan.evaluation.agents.planning import bounded

    box = ActionBounds(-50.0, 50.0)
    budget = PlannerConfig(num_samples=30, num_elites=5, iterations=3, init_std=0.1)
    init = torch.zeros(2, 4, 3)

    def cost(actions):  # smooth, minimum at 0.3: far inside the box
        return (actions - 0.3).square().sum(dim=(-2, -1))

    for name in ("cem", "icem", "mppi", "shooting"):
        planner = bounded(make_planner(name, budget, 7), box)
        assert planner.bounds is box
        free = make_planner(name, budget, 7)
        assert free.bounds is None
        torch.testing.assert_close(planner.optimize(cost, init, problem_ids=[3, 4]).actions,
                                   free.optimize(cost, init, problem_ids=[3, 4]).actions, rtol=0, atol=0)
    own = ActionBounds(-0.5, 0.5)
    from planners import CEM

    assert bounded(CEM(bounds=own), box).bounds is own
    stub = object()
    assert bounded(stub, box) is stub and bounded(None, box) is None
