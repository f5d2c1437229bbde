"""The latent world-model planner: a ``planners`` optimiser over a world model's latent rollouts.

Every agent receives a :class:`~wag_plan.evaluation.protocol.PlanRequest` (arrays of
observations only) and returns relative env actions ``(n, steps, 2)``. The env clips
actions into its space ``Box(-1, 1)``; the planning agents therefore search inside it
(their planners are bounded to it in z-scored units, :func:`token_bounds`), so that
every candidate the model scores is an action the env executes as it is.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import Tensor

from envs.pusht_env import RELATIVE_ACTION_HIGH, RELATIVE_ACTION_LOW
from planners import ActionBounds
from wag_plan.evaluation.agents.planning import bounded
from wag_plan.evaluation.config import ProtocolConfig, RuntimeConfig
from wag_plan.evaluation.protocol import LatentState, LatentWorldModel, PlanRequest
from wag_plan.evaluation.report.cost_history import CostTrace
from wag_plan.evaluation.world_model.costs import LatentCost, blocks_in_budget

GPU_ROLLOUT_CHUNK = 16_384

PlannerFactory = Callable[[int], Any]
"""seed -> a fresh ``planners`` optimiser."""

Proposal = Callable[[LatentState, LatentState, np.ndarray], Tensor]
"""(last observed latents (n, ...), goal latents (n, ...), env steps executed so far (n,) int64)
-> z-scored action blocks (n, H, 2 f)."""


def token_bounds(normalize: Callable[[np.ndarray], Tensor], frameskip: int) -> ActionBounds:
    """The env's relative action space ``Box(-1, 1)`` in z-scored token units: bounds (2 f,).

    normalize: raw relative action blocks (..., f, 2) -> z-scored tokens (..., 2 f) (a model's
    ``normalize_actions``). z-scoring is increasing per component, so the box maps to a box.
    """
    low = normalize(np.full((1, frameskip, 2), RELATIVE_ACTION_LOW, dtype=np.float64))
    high = normalize(np.full((1, frameskip, 2), RELATIVE_ACTION_HIGH, dtype=np.float64))
    return ActionBounds(torch.as_tensor(low).reshape(-1).double().cpu(),
                        torch.as_tensor(high).reshape(-1).double().cpu())


def clip_to_action_space(actions: np.ndarray) -> np.ndarray:
    """Relative actions (...) clipped into ``Box(-1, 1)``: a bounded search's plan comes back from
    z-scored units within rounding (~1e-7) of the faces, and the env is to execute it unclipped."""
    return np.clip(actions, RELATIVE_ACTION_LOW, RELATIVE_ACTION_HIGH)


def plan_seed(seed: int, plan_index: int) -> int:
    """One independent planner seed per (evaluation seed, plan of the episode)."""
    return int(seed) * 1_000 + int(plan_index)


def _near_proposal(cost_fn: Callable[[Tensor], Tensor], proposal: Tensor, weight: float) -> Callable[[Tensor], Tensor]:
    """``cost_fn`` plus ``weight`` x the mean squared distance of each candidate (P, N, H, A) from its
    problem's proposal (P, H, A)."""

    def cost(actions: Tensor) -> Tensor:
        distance = (actions - proposal.to(actions)[:, None]).square().mean(dim=(-2, -1))
        return cost_fn(actions) + weight * distance

    return cost


class LatentPlanningAgent:
    """CEM (or another ``planners`` optimiser) in the latent space of a world model.

    Per plan: encode the observed history and the goal once, then score all
    episodes' candidates (50 episodes x 300 samples = 15,000 per CEM iteration)
    in one cost call per iteration, with the cost of the LAST predicted step (or the
    best one: ``LatentCostConfig.cost_over``).

    proposal: where the search starts (default: the zero action, the protocol's
    init); with ``planner_factory`` None the proposal is executed as it is (the env
    clips what falls outside its space, and the evaluation counts it).

    The search runs inside the env's action space (:func:`token_bounds` of the
    model's action statistics; a planner with bounds of its own keeps them), so
    the rollouts score what the env will execute.
    """

    privileged = False

    def __init__(self, model: LatentWorldModel, planner_factory: PlannerFactory | None, cost: LatentCost,
                 protocol: ProtocolConfig, runtime: RuntimeConfig = RuntimeConfig(), name: str = "latent",
                 proposal: Proposal | None = None) -> None:
        if planner_factory is None and proposal is None:
            raise ValueError("an agent without a planner needs a proposal to execute")
        if model.frameskip != protocol.frameskip:
            raise ValueError(f"the model was trained at frameskip {model.frameskip}, the protocol uses "
                             f"{protocol.frameskip}")
        if model.history_len > protocol.history_len:
            raise ValueError(f"the model needs {model.history_len} history frames, the protocol gives "
                             f"{protocol.history_len}")
        self.model, self.planner_factory, self.cost, self.proposal = model, planner_factory, cost, proposal
        self.protocol, self.runtime, self.name = protocol, runtime, name
        self.observes_state = bool(model.observes_state)
        self.seed = 0
        self.cost_trace = CostTrace()
        self._action_bounds: ActionBounds | None = None

    @property
    def action_bounds(self) -> ActionBounds:
        """The env's action space in the model's z-scored token units (2 f,), where the search runs."""
        if self._action_bounds is None:  # built on first use: a proposal-only agent never needs it
            self._action_bounds = token_bounds(self.model.normalize_actions, self.model.frameskip)
        return self._action_bounds

    def reset(self, seed: int) -> None:
        self.seed = int(seed)

    def encode_request(self, request: PlanRequest) -> tuple[LatentState, Tensor, LatentState]:
        """History latents (n, T_h, ...), z-scored history actions (n, T_h - 1, 2 f), goal latents (n, ...)."""
        th = self.model.history_len
        hist_state = request.history_state[:, -th:] if self.observes_state else None
        goal_state = request.goal_state[:, None] if self.observes_state else None
        history = self.model.encode(request.history_pixels[:, -th:], request.history_proprio[:, -th:], hist_state)
        goal = self.model.encode(request.goal_pixels[:, None], request.goal_proprio[:, None], goal_state)
        taken = request.history_actions
        # Not [-(th - 1):]: a model of one history frame (th = 1, the MLP) takes no action.
        hist_actions = self.model.normalize_actions(taken[:, taken.shape[1] - (th - 1):])
        return history, hist_actions, goal.take_time(0)

    def _chunk(self) -> int | None:
        """Candidates per rollout call, or None for one call per problem (shared history)."""
        chunk = self.runtime.rollout_chunk
        if chunk is None:
            return GPU_ROLLOUT_CHUNK if self.model.device.type == "cuda" else None
        if chunk < 1:
            raise ValueError(f"rollout_chunk must be >= 1 or None, got {chunk}")
        return int(chunk)

    def _rollout_cost(self, history: LatentState, history_actions: Tensor, candidates: Tensor, goal: LatentState,
                      final_only: bool, steps: Tensor | None = None) -> Tensor:
        """The latent cost (B,) of the rollout of ``candidates`` (B, H, A); for an ensemble of predictors
        (``member_rollouts``, see evaluation.world_model.ensemble) the mean of every member's cost."""
        member_rollouts = getattr(self.model, "member_rollouts", None)
        if member_rollouts is None:
            predicted = self.model.rollout(history, history_actions, candidates, final_only=final_only)
            return self.cost.of_rollout(predicted, goal, steps)
        costs = [self.cost.of_rollout(pred, goal, steps)
                 for pred in member_rollouts(history, history_actions, candidates, final_only=final_only)]
        return torch.stack(costs).mean(dim=0)

    def cost_fn(self, history: LatentState, hist_actions: Tensor, goal: LatentState,
                blocks: np.ndarray | None = None) -> Callable[[Tensor], Tensor]:
        """The batched cost ``actions (P, N, H, A) -> (P, N)`` for the ``planners`` package.

        The planner hands over every candidate of every problem in one call per
        iteration; inside, the predictor runs either once per problem with that
        problem's history shared by its N candidates (CPU default), or in chunks of
        ``rollout_chunk`` candidates that may span problems. blocks: (P,) leading
        action blocks of each problem's plan that count (``blocks_in_budget``); None = all.
        The predictor rolls out only those (a rollout is causal, so the blocks it does
        predict come out the same).
        """
        chunk = self._chunk()
        final_only = self.cost.reads_last_step_only

        def per_problem(flat: Tensor, p: int, n: int) -> Tensor:
            out = []
            for i in range(p):
                hist = LatentState(history.slots[i:i + 1], history.proprio[i:i + 1])
                ahead = flat[i * n:(i + 1) * n] if blocks is None else flat[i * n:(i + 1) * n, :int(blocks[i])]
                target = LatentState(goal.slots[i:i + 1], goal.proprio[i:i + 1])  # broadcasts over n
                out.append(self._rollout_cost(hist, hist_actions[i:i + 1], ahead, target, final_only))
            return torch.cat(out)

        def chunked(flat: Tensor, p: int, n: int, size: int) -> Tensor:
            out = []
            for r0 in range(0, p * n, size):
                r1 = min(r0 + size, p * n)
                problem = torch.arange(r0, r1, device=flat.device) // n
                hist = LatentState(history.slots[problem], history.proprio[problem])
                target = LatentState(goal.slots[problem], goal.proprio[problem])
                if blocks is None:
                    out.append(self._rollout_cost(hist, hist_actions[problem], flat[r0:r1], target, final_only))
                    continue
                steps = torch.as_tensor(blocks, device=flat.device)[problem]
                longest = int(steps.max())
                out.append(self._rollout_cost(hist, hist_actions[problem], flat[r0:r1, :longest], target, False,
                                              steps))
            return torch.cat(out)

        def cost(actions: Tensor) -> Tensor:
            p, n, h, a = actions.shape
            flat = actions.reshape(p * n, h, a).to(self.model.device, torch.float32)
            costs = per_problem(flat, p, n) if chunk is None else chunked(flat, p, n, chunk)
            return costs.reshape(p, n).to(actions.device)

        return cost

    def plan(self, request: PlanRequest, plan_index: int) -> np.ndarray:
        proto = self.protocol
        with torch.inference_mode():
            history, hist_actions, goal = self.encode_request(request)
            if self.proposal is None:
                init = torch.zeros(request.n, proto.horizon, proto.action_dim, device=self.model.device)
            else:
                steps_done = proto.budget_steps - np.asarray(request.steps_left, dtype=np.int64)
                init = self.proposal(history.take_time(-1), goal, steps_done).to(self.model.device, torch.float32)
            if self.planner_factory is None:
                chosen = init
            else:
                planner = bounded(self.planner_factory(plan_seed(self.seed, plan_index)), self.action_bounds)
                blocks = (blocks_in_budget(request.steps_left, proto.frameskip, proto.horizon)
                          if self.cost.config.within_budget else None)
                cost_fn = self.cost_fn(history, hist_actions, goal, blocks)
                if self.proposal is not None and self.cost.config.proposal_weight > 0:
                    cost_fn = _near_proposal(cost_fn, init, self.cost.config.proposal_weight)
                plan = planner.optimize(cost_fn, init,
                                        problem_ids=[int(i) for i in request.problem_ids])
                self.cost_trace.record(plan_index, plan.history)
                chosen = plan.actions
            actions = self.model.denormalize_actions(chosen)  # (n, H, f, 2)
        actions = actions.reshape(request.n, proto.horizon * proto.frameskip, 2)
        return actions if self.planner_factory is None else clip_to_action_space(actions)
