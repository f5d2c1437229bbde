"""Tests of the planner library (``planners/``): tiny problems, CPU, seconds in total."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import planners
from planners import (
    CEM,
    ICEM,
    MPPI,
    ActionBounds,
    EarlyStopping,
    NonFiniteCostError,
    RandomShooting,
    RecedingHorizon,
    shift_plan,
)

REPO_ROOT = Path(__file__).resolve().parents[1]
P, H, A = 3, 3, 2
# Known optimum: one target sequence per problem, all within ~1 std of the zero init.
TARGET = torch.tensor(
    [
        [[0.5, -1.0], [-0.5, 1.0], [0.5, -1.0]],
        [[0.8, 0.2], [-0.8, -0.2], [0.8, 0.2]],
        [[-0.3, 0.6], [0.3, -0.6], [-0.3, 0.6]],
    ]
)


def quadratic(target: torch.Tensor):
    """cost(actions (P, N, H, A)) = ||actions - target||^2, minimum 0 at target (P, H, A)."""
    return lambda actions: ((actions - target.unsqueeze(1)) ** 2).sum(dim=(-2, -1))


@pytest.fixture(autouse=True)
def single_thread():
    # Tiny problems gain nothing from intra-op threads, and on a shared 2-core
    # machine OpenMP threads contending with other jobs make each call ~30x slower.
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


class Recorder:
    """Wraps a cost function and keeps a copy of every population it is called with."""

    def __init__(self, cost_fn):
        self.cost_fn = cost_fn
        self.populations: list[torch.Tensor] = []

    def __call__(self, actions: torch.Tensor) -> torch.Tensor:
        self.populations.append(actions.clone())
        return self.cost_fn(actions)


def small(cls, **overrides):
    """A fast configuration of each planner (cheap enough for dozens of calls)."""
    settings = {
        CEM: dict(num_samples=64, num_elites=8, iterations=5),
        ICEM: dict(num_samples=64, num_elites=8, iterations=5),
        MPPI: dict(num_samples=64, iterations=5),
        RandomShooting: dict(num_samples=64),
    }[cls]
    return cls(**{**settings, **overrides})


ALL_PLANNERS = [CEM, ICEM, MPPI, RandomShooting]


# ------------------------------------------------------------------ solving quadratics
@pytest.mark.parametrize(
    "planner, tolerance",
    [
        (CEM(seed=0), 1e-4),  # the published defaults
        (ICEM(iterations=20, population_decay=1.0, seed=0), 1e-2),
        (ICEM(num_samples=100, num_elites=10, iterations=20, seed=0), 0.1),  # decaying population
        (MPPI(num_samples=200, iterations=30, temperature=0.1, momentum=0.5, adapt_std=True, seed=0), 0.1),
    ],
    ids=["cem-defaults", "icem-constant-population", "icem-decaying-population", "mppi"],
)
def test_iterative_planners_solve_a_quadratic(planner, tolerance):
    plan = planner.optimize(quadratic(TARGET), torch.zeros(P, H, A))
    assert plan.actions.shape == (P, H, A)
    assert (plan.actions - TARGET).abs().max() < tolerance
    # The reported cost is the cost of the returned actions.
    torch.testing.assert_close(plan.costs, quadratic(TARGET)(plan.actions.unsqueeze(1))[:, 0])


def test_random_shooting_solves_a_low_dimensional_quadratic():
    target = torch.tensor([[[0.5, -1.0]], [[1.5, 0.2]]])
    plan = RandomShooting(num_samples=4000, seed=0).optimize(quadratic(target), torch.zeros(2, 1, 2))
    assert (plan.actions - target).abs().max() < 0.1
    assert plan.history.best.shape == (1, 2)


def test_cem_defaults_match_the_reference_protocol():
    cem = CEM()
    assert (cem.num_samples, cem.num_elites, cem.iterations, cem.init_std) == (300, 30, 30, 1.0)
    assert cem.early_stopping is None and not cem.return_best and cem.momentum == 0.0
    recorder = Recorder(quadratic(TARGET))
    plan = cem.optimize(recorder, torch.zeros(P, H, A))
    # 30 iterations of 300 samples, then one evaluation of the returned mean.
    assert [tuple(p.shape) for p in recorder.populations] == [(P, 300, H, A)] * 30 + [(P, 1, H, A)]
    # The current mean is sample 0 of every population (zeros at the first iteration).
    assert torch.equal(recorder.populations[0][:, 0], torch.zeros(P, H, A))
    assert plan.history.best.shape == plan.history.elite_mean.shape == (30, P)
    assert plan.iterations.tolist() == [30] * P
    assert plan.elites.shape == (P, 30, H, A)


def test_planners_satisfy_the_protocol():
    for cls in ALL_PLANNERS:
        assert isinstance(cls(), planners.Planner)


# ------------------------------------------------------------------------ determinism
@pytest.mark.parametrize("cls", ALL_PLANNERS)
def test_same_seed_gives_bitwise_identical_plans(cls):
    init = torch.zeros(P, H, A)
    first = small(cls, seed=7).optimize(quadratic(TARGET), init)
    second = small(cls, seed=7).optimize(quadratic(TARGET), init)
    other = small(cls, seed=8).optimize(quadratic(TARGET), init)
    assert torch.equal(first.actions, second.actions)
    assert torch.equal(first.history.best, second.history.best)
    assert not torch.equal(first.actions, other.actions)


def test_manual_seed_resets_and_calls_advance_the_state():
    cem = small(CEM, seed=3)
    init = torch.zeros(P, H, A)
    first = cem.optimize(quadratic(TARGET), init).actions
    second = cem.optimize(quadratic(TARGET), init).actions
    assert not torch.equal(first, second)  # each call draws fresh noise
    cem.manual_seed(3)
    assert torch.equal(cem.optimize(quadratic(TARGET), init).actions, first)


# ------------------------------------------------------------- batch independence
@pytest.mark.parametrize("cls", ALL_PLANNERS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_a_problem_alone_gives_its_in_batch_result_exactly(cls, dtype):
    target = TARGET.to(dtype)
    batch = small(cls, seed=5).optimize(quadratic(target), torch.zeros(P, H, A, dtype=dtype))
    for i in range(P):
        alone = small(cls, seed=5).optimize(
            quadratic(target[i : i + 1]), torch.zeros(1, H, A, dtype=dtype), problem_ids=[i]
        )
        assert torch.equal(alone.actions[0], batch.actions[i])
        assert torch.equal(alone.costs[0], batch.costs[i])
        assert torch.equal(alone.history.elite_mean[:, 0], batch.history.elite_mean[:, i])


@pytest.mark.parametrize("cls", [CEM, MPPI])
def test_batch_independence_survives_multithreaded_reductions(cls):
    # Populations above torch's parallel grain size (32768 elements) are reduced
    # by several threads; the per-problem results must still be bit-identical.
    torch.set_num_threads(2)
    n_problems, horizon, action_dim = 8, 5, 4
    target = torch.linspace(-1, 1, n_problems * horizon * action_dim).view(n_problems, horizon, action_dim)
    planner = dict(num_samples=300, iterations=3)
    batch = cls(seed=9, **planner).optimize(quadratic(target), torch.zeros(n_problems, horizon, action_dim))
    alone = cls(seed=9, **planner).optimize(quadratic(target[5:6]), torch.zeros(1, horizon, action_dim),
                                            problem_ids=[5])
    assert torch.equal(alone.actions[0], batch.actions[5])


def test_problem_ids_follow_the_problem_not_its_position():
    reversed_ids = [2, 1, 0]
    batch = small(CEM, seed=1).optimize(quadratic(TARGET), torch.zeros(P, H, A))
    flipped = small(CEM, seed=1).optimize(
        quadratic(TARGET.flip(0)), torch.zeros(P, H, A), problem_ids=reversed_ids
    )
    assert torch.equal(flipped.actions.flip(0), batch.actions)


def test_batch_independence_holds_with_early_stopping():
    # Problem 1 has a flat cost, so it stalls and stops long before problem 0.
    def cost(actions):
        costs = quadratic(TARGET[: actions.shape[0]])(actions)
        return torch.cat([costs[:1], torch.zeros_like(costs[1:])]) if actions.shape[0] > 1 else costs

    cem = dict(num_samples=64, num_elites=8, iterations=20, early_stopping=EarlyStopping(patience=2))
    batch = CEM(seed=2, **cem).optimize(cost, torch.zeros(2, H, A))
    assert batch.iterations.tolist()[1] == 3  # improves once (from +inf), then stalls twice
    assert batch.iterations.tolist()[0] > 3
    assert batch.history.best.shape[0] == batch.iterations.max()
    alone = CEM(seed=2, **cem).optimize(cost, torch.zeros(1, H, A), problem_ids=[0])
    assert torch.equal(alone.actions[0], batch.actions[0])
    assert alone.iterations.tolist() == batch.iterations.tolist()[:1]


def test_early_stopping_is_off_by_default():
    flat = lambda actions: torch.zeros(actions.shape[:2])  # noqa: E731
    assert small(CEM, iterations=12).optimize(flat, torch.zeros(P, H, A)).iterations.tolist() == [12] * P


def test_problem_ids_must_be_distinct_and_one_per_problem():
    with pytest.raises(ValueError, match="distinct"):
        small(CEM).optimize(quadratic(TARGET), torch.zeros(P, H, A), problem_ids=[0, 0, 1])
    with pytest.raises(ValueError, match="entries"):
        small(CEM).optimize(quadratic(TARGET), torch.zeros(P, H, A), problem_ids=[0, 1])


# ------------------------------------------------------------------------------ bounds
@pytest.mark.parametrize(
    "planner",
    [
        small(CEM, bounds=(-0.4, 0.4)),
        small(CEM, bounds=ActionBounds(-0.4, 0.4, mode="truncate")),
        small(ICEM, bounds=ActionBounds(-0.4, 0.4, mode="truncate")),
        small(MPPI, bounds=(-0.4, 0.4)),
        small(RandomShooting, bounds=(-0.4, 0.4), distribution="uniform"),
    ],
    ids=["cem-clip", "cem-truncate", "icem-truncate", "mppi-clip", "random-uniform"],
)
def test_every_candidate_and_the_result_respect_the_bounds(planner):
    recorder = Recorder(quadratic(TARGET))  # the optimum lies partly outside the box
    proposals = torch.full((P, 2, H, A), 5.0)  # out-of-box proposals get clipped too
    plan = planner.optimize(recorder, torch.zeros(P, H, A), proposals=proposals)
    for population in recorder.populations:
        assert population.min() >= -0.4 and population.max() <= 0.4
    assert plan.actions.min() >= -0.4 and plan.actions.max() <= 0.4


def test_cem_with_bounds_ends_on_the_face_nearest_the_optimum():
    plan = CEM(bounds=(-0.4, 0.4), seed=0).optimize(quadratic(TARGET), torch.zeros(P, H, A))
    torch.testing.assert_close(plan.actions, TARGET.clamp(-0.4, 0.4), atol=1e-3, rtol=0)


def test_per_dimension_tensor_bounds():
    low, high = torch.tensor([-0.1, -2.0]), torch.tensor([0.1, 2.0])
    recorder = Recorder(quadratic(TARGET))
    small(CEM, bounds=(low, high)).optimize(recorder, torch.zeros(P, H, A))
    population = recorder.populations[0]
    assert (population >= low).all() and (population <= high).all()
    assert population[..., 1].abs().max() > 0.5  # the wide dimension is not squeezed


def _truncated_normal_mean(a: float, b: float) -> float:
    pdf = lambda x: math.exp(-x * x / 2) / math.sqrt(2 * math.pi)  # noqa: E731
    if a > 0:  # the mass from the upper tail, or it cancels to nothing in float64
        mass = 0.5 * (math.erfc(a / math.sqrt(2)) - math.erfc(b / math.sqrt(2)))
    else:
        mass = 0.5 * (math.erfc(-b / math.sqrt(2)) - math.erfc(-a / math.sqrt(2)))
    return (pdf(a) - pdf(b)) / mass


@pytest.mark.parametrize("low, high", [(0.0, 10.0), (-10.0, 0.0), (5.0, 6.0), (-1.0, 0.5),
                                       (8.0, 8.5), (9.0, 9.5), (-9.5, -9.0)])  # the far tail too
def test_truncate_mode_samples_the_truncated_normal(low, high):
    recorder = Recorder(lambda actions: actions[..., 0, 0])
    planner = RandomShooting(num_samples=20000, bounds=ActionBounds(low, high, "truncate"), include_mean="never")
    planner.optimize(recorder, torch.zeros(1, 1, 1))
    samples = recorder.populations[0].flatten().double()
    assert samples.min() >= low and samples.max() <= high
    assert abs(float(samples.mean()) - _truncated_normal_mean(low, high)) < 0.02
    assert float(((samples == low) | (samples == high)).double().mean()) < 1e-3  # no pile-up on the faces


def test_clip_mode_piles_up_on_the_faces():
    recorder = Recorder(lambda actions: actions[..., 0, 0])
    RandomShooting(num_samples=20000, bounds=(0.0, 10.0), include_mean="never").optimize(
        recorder, torch.zeros(1, 1, 1)
    )
    assert abs(float((recorder.populations[0] == 0.0).double().mean()) - 0.5) < 0.02


def test_invalid_bounds_raise():
    with pytest.raises(ValueError, match="low < high"):
        ActionBounds(1.0, -1.0)
    with pytest.raises(ValueError, match="mode"):
        ActionBounds(-1.0, 1.0, mode="reflect")
    with pytest.raises(ValueError, match="finite bounds"):
        RandomShooting(distribution="uniform")
    with pytest.raises(ValueError, match="broadcast"):
        small(CEM, bounds=(torch.zeros(3), torch.ones(3))).optimize(quadratic(TARGET), torch.zeros(P, H, A))


# ------------------------------------------------------------------ non-finite costs
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")])
def test_non_finite_costs_never_become_elites(bad):
    # Infeasible where the first action coordinate is positive. -inf would win a
    # naive argmin; here it must be treated as +inf.
    def cost(actions):
        costs = quadratic(TARGET)(actions)
        return torch.where(actions[..., 0, 0] > 0, torch.full_like(costs, bad), costs)

    plan = small(CEM, iterations=3).optimize(cost, torch.zeros(P, H, A))
    assert (plan.elites[..., 0, 0] <= 0).all()
    assert torch.isfinite(plan.history.best).all() and torch.isfinite(plan.history.elite_mean).all()
    assert (plan.actions[..., 0, 0] <= 0).all()


def test_refit_uses_only_the_finite_elites_when_there_are_too_few():
    # Only samples 1..3 of each population are finite: 3 feasible elites out of 8.
    def cost(actions):
        costs = torch.full(actions.shape[:2], float("nan"))
        costs[:, 1:4] = quadratic(TARGET)(actions[:, 1:4])
        return costs

    recorder = Recorder(cost)
    plan = small(CEM, iterations=1, include_mean="never").optimize(recorder, torch.zeros(P, H, A))
    torch.testing.assert_close(plan.actions, recorder.populations[0][:, 1:4].mean(dim=1))


def test_mppi_gives_non_finite_costs_zero_weight():
    def cost(actions):
        costs = quadratic(TARGET)(actions)
        return torch.where(actions[..., 0, 0] > 0, torch.full_like(costs, float("nan")), costs)

    recorder = Recorder(cost)
    plan = small(MPPI, iterations=1).optimize(recorder, torch.zeros(P, H, A))
    # A weighted mean of samples with first coordinate <= 0 has first coordinate <= 0.
    assert torch.isfinite(plan.actions).all() and (plan.actions[..., 0, 0] <= 0).all()


@pytest.mark.parametrize("cls", ALL_PLANNERS)
def test_all_non_finite_costs_raise_a_clear_error(cls):
    def cost(actions):
        costs = quadratic(TARGET)(actions)
        costs[1] = float("nan")  # problem 1 is hopeless
        return costs

    with pytest.raises(NonFiniteCostError, match=r"problem index\(es\) \[1\]"):
        small(cls).optimize(cost, torch.zeros(P, H, A))


# ------------------------------------------------------------------ bad shapes / settings
@pytest.mark.parametrize(
    "wrong",
    [
        lambda c: c.flatten(),
        lambda c: c.unsqueeze(-1),
        lambda c: c.T.contiguous(),
        lambda c: c[:, :-1],
    ],
    ids=["flat", "trailing-1", "transposed", "too-few-samples"],
)
@pytest.mark.parametrize("cls", ALL_PLANNERS)
def test_wrong_cost_shape_raises_naming_both_shapes(cls, wrong):
    cost = lambda actions: wrong(quadratic(TARGET)(actions))  # noqa: E731
    planner = small(cls)
    with pytest.raises(ValueError) as info:
        planner.optimize(cost, torch.zeros(P, H, A))
    message = str(info.value)
    assert f"({P}, {planner.num_samples})" in message  # expected
    bad_shape = tuple(wrong(torch.zeros(P, planner.num_samples)).shape)
    assert str(bad_shape) in message  # given


def test_cost_must_return_a_tensor():
    with pytest.raises(ValueError, match="must return a tensor"):
        small(CEM).optimize(lambda actions: actions.sum().item(), torch.zeros(P, H, A))


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: CEM(num_samples=10, num_elites=11), "num_elites"),
        (lambda: CEM(num_elites=0), "num_elites"),
        (lambda: CEM(iterations=0), "iterations"),
        (lambda: CEM(init_std=0.0), "init_std"),
        (lambda: CEM(init_std=-1.0), "init_std"),
        (lambda: CEM(momentum=1.0), "momentum"),
        (lambda: CEM(include_mean="sometimes"), "include_mean"),
        (lambda: CEM(seed=-1), "seed"),
        (lambda: CEM(num_samples=2.5), "num_samples"),
        (lambda: ICEM(num_samples=10, num_elites=11), "num_elites"),
        (lambda: ICEM(keep_fraction=1.5), "keep_fraction"),
        (lambda: ICEM(population_decay=0.5), "population_decay"),
        (lambda: ICEM(noise_beta=-1.0), "noise_beta"),
        (lambda: MPPI(temperature=0.0), "temperature"),
        (lambda: MPPI(iterations=0), "iterations"),
        (lambda: RandomShooting(num_samples=0), "num_samples"),
        (lambda: EarlyStopping(patience=0), "patience"),
    ],
)
def test_invalid_settings_raise_at_construction(make, message):
    with pytest.raises(ValueError, match=message):
        make()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(init_mean=torch.zeros(P, 0, A)), "horizon == 0"),
        (dict(init_mean=torch.zeros(0, H, A)), "n_problems == 0"),
        (dict(init_mean=torch.zeros(H, A)), "shape"),
        (dict(init_mean=torch.zeros(P, H, A, dtype=torch.long)), "floating"),
        (dict(init_mean=torch.full((P, H, A), float("nan"))), "non-finite"),
        (dict(init_std=0.0), "init_std"),
        (dict(init_std=torch.tensor([1.0, -1.0])), "init_std"),
        (dict(init_std=torch.ones(4)), "broadcast"),
        (dict(proposals=torch.zeros(P, 2, H + 1, A)), "proposals"),
    ],
)
@pytest.mark.parametrize("cls", ALL_PLANNERS)
def test_invalid_optimize_inputs_raise(cls, kwargs, message):
    kwargs = {"init_mean": torch.zeros(P, H, A), **kwargs}
    with pytest.raises(ValueError, match=message):
        small(cls).optimize(quadratic(TARGET), **kwargs)


# ------------------------------------------------------------ warm starts and proposals
@pytest.mark.parametrize("cls", [CEM, ICEM])
def test_a_proposal_at_the_optimum_is_found_in_one_iteration(cls):
    recorder = Recorder(quadratic(TARGET))
    proposals = torch.cat([torch.randn(P, 3, H, A, generator=torch.Generator().manual_seed(0)),
                           TARGET.unsqueeze(1)], dim=1)
    plan = small(cls, iterations=1, return_best=True).optimize(recorder, torch.zeros(P, H, A), proposals=proposals)
    assert torch.equal(plan.actions, TARGET)
    assert plan.costs.tolist() == [0.0] * P and plan.history.best[0].tolist() == [0.0] * P
    # Proposals are extra candidates: the random population keeps its size.
    assert recorder.populations[0].shape == (P, 64 + 4, H, A)


def test_proposals_join_only_the_first_population():
    recorder = Recorder(quadratic(TARGET))
    small(CEM, iterations=3).optimize(recorder, torch.zeros(P, H, A), proposals=torch.zeros(P, 5, H, A))
    assert [p.shape[1] for p in recorder.populations] == [64 + 5, 64, 64, 1]


def test_init_std_override_sets_the_first_spread():
    recorder = Recorder(quadratic(TARGET))
    std = torch.tensor([1e-3, 1.0])  # per action dimension
    small(CEM, iterations=1).optimize(recorder, torch.zeros(P, H, A), init_std=std)
    spread = recorder.populations[0].std(dim=(0, 1, 2))
    assert spread[0] < 1e-2 and 0.8 < spread[1] < 1.2


def test_icem_reuses_elites_and_shrinks_its_population():
    icem = ICEM(num_samples=100, num_elites=10, iterations=4, keep_fraction=0.3, population_decay=2.0)
    recorder = Recorder(quadratic(TARGET))
    icem.optimize(recorder, torch.zeros(P, H, A))
    assert icem.population_sizes == (100, 50, 25, 20)  # floor at 2 * num_elites
    assert [p.shape[1] for p in recorder.populations] == [100, 50 + 3, 25 + 3, 20 + 3]
    # The 3 kept elites are re-scored at the end of the next population.
    previous, current = recorder.populations[0], recorder.populations[1]
    costs = quadratic(TARGET)(previous)
    best = previous[torch.arange(P)[:, None], costs.argsort(dim=1)[:, :3]]
    torch.testing.assert_close(current[:, -3:], best)


def test_icem_noise_is_smooth_for_large_beta():
    def lag_one_correlation(beta):
        recorder = Recorder(lambda actions: actions[..., 0, 0])
        ICEM(num_samples=4000, iterations=1, noise_beta=beta, include_mean="never").optimize(
            recorder, torch.zeros(1, 16, 1)
        )
        x = recorder.populations[0][0, :, :, 0]  # (N, H)
        return float(torch.corrcoef(torch.stack([x[:, :-1].flatten(), x[:, 1:].flatten()]))[0, 1]), x

    white, x_white = lag_one_correlation(0.0)
    smooth, x_smooth = lag_one_correlation(3.0)
    assert abs(white) < 0.05 and smooth > 0.8
    for x in (x_white, x_smooth):  # unit marginal variance either way
        assert 0.9 < float(x.std()) < 1.1


# -------------------------------------------------------------------- receding horizon
def test_shift_plan_drops_the_executed_prefix():
    actions = torch.arange(2 * 4 * 2, dtype=torch.float32).view(2, 4, 2)
    zeros = shift_plan(actions, 1, fill="zeros")
    assert torch.equal(zeros[:, :3], actions[:, 1:]) and torch.equal(zeros[:, 3], torch.zeros(2, 2))
    last = shift_plan(actions, 2, fill="last")
    assert torch.equal(last[:, :2], actions[:, 2:])
    assert torch.equal(last[:, 2:], actions[:, 3:].expand(2, 2, 2))
    assert torch.equal(shift_plan(actions, 0), actions) and shift_plan(actions, 0) is not actions
    assert torch.equal(shift_plan(actions, 4), torch.zeros_like(actions))
    elites = actions.unsqueeze(1).expand(2, 5, 4, 2)  # any leading dimensions
    assert torch.equal(shift_plan(elites, 1)[:, 3], zeros)
    for bad in (-1, 5):
        with pytest.raises(ValueError, match="steps"):
            shift_plan(actions, bad)
    with pytest.raises(ValueError, match="fill"):
        shift_plan(actions, 1, fill="mean")


def test_receding_horizon_executes_shifts_and_warm_starts():
    recorder = Recorder(quadratic(TARGET))
    mpc = RecedingHorizon(small(CEM, iterations=2), execute_steps=2, fill="last", reuse_elites=4)
    mpc.reset(torch.zeros(P, H, A))
    executed = mpc.act(recorder)
    plan = mpc.last_plan
    assert torch.equal(executed, plan.actions[:, :2])
    assert torch.equal(mpc.warm_start, shift_plan(plan.actions, 2, fill="last"))
    calls_before = len(recorder.populations)
    mpc.act(recorder)
    second_first_population = recorder.populations[calls_before]
    # Next call starts from the shifted plan (sample 0 is the mean) with 4 shifted elites appended.
    assert torch.equal(second_first_population[:, 0], shift_plan(plan.actions, 2, fill="last"))
    assert torch.equal(second_first_population[:, -4:], shift_plan(plan.elites[:, :4], 2, fill="last"))


def test_receding_horizon_keep_takes_a_mask_and_refuses_what_it_would_misread():
    mpc = RecedingHorizon(small(CEM))
    mpc.reset(torch.zeros(3, H, A), problem_ids=[5, 6, 7])
    mpc.keep(torch.tensor([False, True, True]))  # a boolean "still running" mask
    assert mpc.problem_ids == (6, 7) and mpc.warm_start.shape == (2, H, A)
    with pytest.raises(ValueError, match="one entry per problem"):
        mpc.keep(torch.tensor([True]))
    with pytest.raises(ValueError, match="distinct and in 0..1"):
        mpc.keep([1, 1])
    with pytest.raises(ValueError, match="problem_ids must be ints"):
        mpc.reset(torch.zeros(2, H, A), problem_ids=[0.2, 1.7])  # would round onto streams 0 and 1


def test_a_start_outside_clipping_bounds_searches_from_inside_them():
    cost = lambda actions: (actions ** 2).sum(dim=(-2, -1))  # noqa: E731
    for cls in (CEM, ICEM):
        plan = small(cls, iterations=10, bounds=(-1.0, 1.0), seed=0).optimize(cost, torch.full((1, 5, 2), 3.0))
        inside = small(cls, iterations=10, bounds=(-1.0, 1.0), seed=0).optimize(cost, torch.full((1, 5, 2), 1.0))
        assert float(plan.costs) < 0.2 and torch.equal(plan.actions, inside.actions), cls.__name__


def test_inputs_with_gradients_half_precision_and_list_bounds_are_taken():
    cost = quadratic(TARGET)
    proposals = torch.zeros(P, 1, H, A, requires_grad=True)  # e.g. a policy network's output
    small(CEM).optimize(cost, torch.zeros(P, H, A), proposals=proposals,
                        init_std=torch.tensor(0.5, requires_grad=True))
    plan = small(ICEM).optimize(lambda a: cost(a.float()), torch.zeros(P, H, A, dtype=torch.float16))
    assert plan.actions.dtype == torch.float16
    bounds = ActionBounds([-1.0, -2.0], [1.0, 2.0])  # per action dimension, as a list
    plan = small(CEM, bounds=bounds).optimize(cost, torch.zeros(P, H, A))
    assert bool((plan.actions[..., 1].abs() <= 2.0).all())


def test_receding_horizon_keep_preserves_random_streams():
    cost = quadratic(TARGET)
    full = RecedingHorizon(small(CEM, seed=4))
    full.reset(torch.zeros(P, H, A))
    full.act(cost)
    subset = RecedingHorizon(small(CEM, seed=4))
    subset.reset(torch.zeros(P, H, A))
    subset.act(cost)
    subset.keep([2])  # problems 0 and 1 finished
    assert subset.problem_ids == (2,)
    second_full = full.act(cost)
    second_subset = subset.act(quadratic(TARGET[2:]))
    assert torch.equal(second_subset[0], second_full[2])


# ------------------------------------------------------------------ packaging / devices
def test_planners_never_imports_the_world_model_or_envs():
    code = (
        "import sys, planners; "
        "assert 'wag_plan' not in sys.modules and 'envs' not in sys.modules, sorted(sys.modules); "
        "assert hasattr(planners, 'CEM')"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


@pytest.mark.parametrize("cls", ALL_PLANNERS)
def test_planners_work_under_inference_mode(cls):
    # The evaluator plans inside torch.inference_mode(); in-place sampling must still work.
    with torch.inference_mode():
        plan = small(cls, bounds=ActionBounds(-1.0, 1.0, "truncate")).optimize(
            quadratic(TARGET), torch.zeros(P, H, A), proposals=torch.zeros(P, 1, H, A)
        )
    assert torch.isfinite(plan.costs).all()


def test_public_api_is_declared():
    for name in planners.__all__:
        assert hasattr(planners, name), name
    assert {"CEM", "ICEM", "MPPI", "RandomShooting", "Plan", "Planner", "shift_plan"} <= set(planners.__all__)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("cls", ALL_PLANNERS)
def test_planners_run_on_cuda_and_stay_deterministic(cls):
    target = TARGET.cuda()
    first = small(cls, seed=1, bounds=(-0.5, 0.5)).optimize(quadratic(target), torch.zeros(P, H, A, device="cuda"))
    second = small(cls, seed=1, bounds=(-0.5, 0.5)).optimize(quadratic(target), torch.zeros(P, H, A, device="cuda"))
    assert first.actions.device.type == "cuda" and first.costs.device.type == "cuda"
    assert torch.equal(first.actions, second.actions)
    alone = small(cls, seed=1, bounds=(-0.5, 0.5)).optimize(
        quadratic(target[1:2]), torch.zeros(1, H, A, device="cuda"), problem_ids=[1]
    )
    assert torch.equal(alone.actions[0], first.actions[1])


# ------------------------------------------------------------------ planners that need more than CEM
def rosenbrock_chain(actions: torch.Tensor) -> torch.Tensor:
    """A narrow curved valley over the whole sequence: each action must follow the previous one
    (x_{i+1} = x_i^2) all the way to the floor at all ones. (P, N, H, A) -> (P, N)."""
    x = actions.flatten(-2)
    return ((1 - x[..., :-1]) ** 2 + 100 * (x[..., 1:] - x[..., :-1] ** 2) ** 2).sum(-1)


def _cem_for_valley() -> CEM:
    return CEM(num_samples=64, num_elites=8, iterations=10, seed=0)


def test_gradient_refinement_follows_a_narrow_valley_that_cem_cannot():
    init = torch.zeros(2, 3, 2)
    vanilla = _cem_for_valley().optimize(rosenbrock_chain, init)
    refined = planners.GradientRefinement(base=_cem_for_valley(), steps=300, lr=0.02).optimize(rosenbrock_chain, init)
    assert bool((vanilla.costs > 1.0).all())  # CEM stalls on the valley's walls
    assert bool((refined.costs < 0.1 * vanilla.costs).all())
    assert torch.allclose(refined.costs, rosenbrock_chain(refined.actions.unsqueeze(1))[:, 0])
    assert refined.history.best.shape == (vanilla.history.best.shape[0] + 1, 2)
    assert torch.equal(refined.history.best[:-1], vanilla.history.best)


def test_gradient_refinement_never_returns_worse_than_its_base_and_is_deterministic():
    init = torch.zeros(2, 3, 2)
    # A learning rate far too large: the steps diverge, so the base plan must be kept.
    wild = planners.GradientRefinement(base=_cem_for_valley(), steps=5, lr=50.0)
    base = _cem_for_valley().optimize(rosenbrock_chain, init)
    plan = wild.optimize(rosenbrock_chain, init)
    assert bool((plan.costs <= base.costs).all())
    again = planners.GradientRefinement(base=_cem_for_valley(), steps=5, lr=50.0).optimize(rosenbrock_chain, init)
    assert torch.equal(plan.actions, again.actions)
    with torch.inference_mode():  # evaluators plan in inference mode
        inside = planners.GradientRefinement(base=_cem_for_valley(), steps=5, lr=50.0).optimize(rosenbrock_chain, init)
    assert torch.equal(plan.actions, inside.actions)


def test_gradient_refinement_refuses_a_cost_without_gradient_and_bad_settings():
    def black_box(actions: torch.Tensor) -> torch.Tensor:
        return rosenbrock_chain(actions).detach()

    with pytest.raises(ValueError, match="not differentiable"):
        planners.GradientRefinement(base=_cem_for_valley(), steps=2).optimize(black_box, torch.zeros(1, 3, 2))
    for bad in (dict(steps=0), dict(lr=0.0), dict(num_refined=0), dict(base="cem")):
        with pytest.raises(ValueError):
            planners.GradientRefinement(**bad)


def test_cem_started_from_a_proposal_finds_a_narrow_well_that_vanilla_cem_misses():
    """The cost is flat except in a narrow well far from the zero init: only a proposal that
    already knows the consistent action sequence (a learned policy's job) leads CEM into it."""
    center = torch.full((2, 5, 2), 2.0)
    center[:, ::2] = -2.0

    def well(actions: torch.Tensor) -> torch.Tensor:
        return 1.0 - torch.exp(-((actions - center[:, None]) ** 2).sum(dim=(-2, -1)) / (2 * 0.5 ** 2))

    vanilla = CEM(seed=0).optimize(well, torch.zeros(2, 5, 2))
    proposal = center + 0.3 * torch.randn(center.shape, generator=torch.Generator().manual_seed(0))
    seeded = CEM(seed=0, init_std=0.5).optimize(well, proposal)
    assert bool((vanilla.costs > 0.99).all())
    assert bool((seeded.costs < 0.05).all())
