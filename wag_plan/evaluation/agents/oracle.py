"""The oracle baseline: the planner with the TRUE simulator as its model.

The only agent given the simulator (``privileged = True``): it receives the
current snapshots and goal states, rolls every candidate out on private worlds
restored from those snapshots, and scores the last step with the success
metric's errors. It shows what a perfect world model could reach on the
evaluated goals with the same planner, so a world model's success rate should
be read against it.
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np
import torch
from torch import Tensor

from envs.pusht_env import RELATIVE_ACTION_HIGH, RELATIVE_ACTION_LOW
from planners import ActionBounds
from wag_plan.evaluation.agents.latent import PlannerFactory, clip_to_action_space, plan_seed
from wag_plan.evaluation.agents.planning import bounded
from wag_plan.evaluation.agents.simulate import rollout_costs, rollout_states
from wag_plan.evaluation.config import OracleCostConfig, ProtocolConfig
from wag_plan.evaluation.protocol import PlanRequest, PrivilegedPlanRequest
from wag_plan.evaluation.report.cost_history import CostTrace


class SimulatorPool:
    """Scores candidates in the simulator, split over ``workers`` processes by problem."""

    def __init__(self, workers: int = 1) -> None:
        self.workers = max(1, int(workers))
        self._pool: ProcessPoolExecutor | None = None

    def costs(self, snapshots: np.ndarray, goals: np.ndarray, actions_rel: np.ndarray,
              cost: OracleCostConfig) -> np.ndarray:
        """(P, 10), (P, 7), (P, N, T, 2) -> (P, N)."""
        return self._map(rollout_costs, (snapshots, goals, actions_rel), cost.pos_scale_px, cost.angle_scale_rad,
                         cost.cost_over)

    def states(self, snapshots: np.ndarray, actions_rel: np.ndarray, every_step: bool) -> np.ndarray:
        """(P, 10), (P, N, T, 2) -> (P, N, T or 1, 7) observation states (``rollout_states`` with the
        agent's velocity), split over the workers by problem."""
        return self._map(rollout_states, (snapshots, actions_rel), every_step, True)

    def _map(self, fn: Any, per_problem: tuple[np.ndarray, ...], *shared: Any) -> np.ndarray:
        """``fn(*per_problem, *shared)``, the per-problem arrays (first axis P) split over the workers."""
        p = len(per_problem[0])
        if self.workers == 1 or p < 2:
            return fn(*per_problem, *shared)
        if self._pool is None:
            # fork (as torch's DataLoader workers): the workers run only numpy and pymunk, never
            # torch, and fork needs no importable __main__ (spawn would re-run a calling script).
            method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
            self._pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context(method))
        parts = np.array_split(np.arange(p), min(self.workers, p))
        futures = [self._pool.submit(fn, *(a[ix] for a in per_problem), *shared) for ix in parts]
        return np.concatenate([f.result() for f in futures])

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None


class OracleAgent:
    """CEM over the true simulator; candidates live in the same z-scored action space as a
    world model's (data mean/std per relative action component).

    start_from: an agent whose plan (relative actions (n, steps, 2), from observations only,
    e.g. the proposal policy) is where the search starts; None = the zero action.

    The search runs inside the env's action space ``Box(-1, 1)`` (in token units), and the
    simulated rollouts clip as the env does (``simulate.rollout_states``).
    """

    name = "oracle"
    privileged = True
    observes_state = False

    def __init__(self, planner_factory: PlannerFactory, protocol: ProtocolConfig, action_mean: np.ndarray,
                 action_std: np.ndarray, cost: OracleCostConfig = OracleCostConfig(), workers: int = 1,
                 start_from: Any | None = None) -> None:
        self.planner_factory, self.protocol, self.cost, self.start_from = planner_factory, protocol, cost, start_from
        # The loop puts observed states into requests only for agents that read them (state encoders).
        self.observes_state = bool(getattr(start_from, "observes_state", False))
        f = protocol.frameskip
        # One action token = f relative actions, step-major: tile the 2-d statistics.
        self.mean = np.tile(np.asarray(action_mean, dtype=np.float64).reshape(2), f)
        self.std = np.tile(np.asarray(action_std, dtype=np.float64).reshape(2), f)
        # The env's action space in token units (2 f,): z-scoring is increasing per component.
        self.action_bounds = ActionBounds(torch.as_tensor((RELATIVE_ACTION_LOW - self.mean) / self.std),
                                          torch.as_tensor((RELATIVE_ACTION_HIGH - self.mean) / self.std))
        self.pool = SimulatorPool(workers)
        self.seed = 0
        self.cost_trace = CostTrace()

    def reset(self, seed: int) -> None:
        self.seed = int(seed)
        if self.start_from is not None:
            self.start_from.reset(seed)

    def _to_rel(self, tokens: np.ndarray) -> np.ndarray:
        """(..., H, 2 f) z-scored tokens -> (..., H * f, 2) relative actions."""
        rel = tokens * self.std + self.mean
        return rel.reshape(*tokens.shape[:-2], -1, 2)

    def _to_tokens(self, rel: np.ndarray) -> np.ndarray:
        """(n, H * f, 2) relative actions -> (n, H, 2 f) z-scored tokens."""
        p = self.protocol
        return (np.asarray(rel, dtype=np.float64).reshape(len(rel), p.horizon, p.action_dim) - self.mean) / self.std

    def plan(self, request: PlanRequest, plan_index: int) -> np.ndarray:  # type: ignore[override]
        if not isinstance(request, PrivilegedPlanRequest):
            raise TypeError("the oracle needs a PrivilegedPlanRequest (the loop gives one to privileged agents)")
        snapshots = np.asarray(request.sim_state, dtype=np.float64)
        goals = np.asarray(request.true_goal_state, dtype=np.float64)
        p = self.protocol
        # Env steps simulated per problem: the whole plan, or (within_budget) what the budget has left.
        steps = np.full(request.n, p.horizon * p.frameskip, dtype=np.int64)
        if self.cost.within_budget:
            steps = np.minimum(steps, np.maximum(np.asarray(request.steps_left, dtype=np.int64), 1))

        def cost_fn(actions: Tensor) -> Tensor:
            rel = self._to_rel(actions.detach().cpu().double().numpy())  # (P, N, T, 2)
            costs = np.empty(rel.shape[:2])
            for length in np.unique(steps):
                ix = np.flatnonzero(steps == length)
                costs[ix] = self.pool.costs(snapshots[ix], goals[ix], rel[ix, :, :length], self.cost)
            return torch.as_tensor(costs, dtype=actions.dtype, device=actions.device)

        planner = bounded(self.planner_factory(plan_seed(self.seed, plan_index)), self.action_bounds)
        if self.start_from is None:
            init = torch.zeros(request.n, p.horizon, p.action_dim, dtype=torch.float64)
        else:
            init = torch.as_tensor(self._to_tokens(self.start_from.plan(request.observations_only(), plan_index)))
        with torch.inference_mode():
            plan = planner.optimize(cost_fn, init, problem_ids=[int(i) for i in request.problem_ids])
        self.cost_trace.record(plan_index, plan.history)
        return clip_to_action_space(self._to_rel(plan.actions.cpu().numpy()))

    def close(self) -> None:
        self.pool.close()
