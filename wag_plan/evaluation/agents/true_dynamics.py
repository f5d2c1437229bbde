"""The latent oracle: the TRUE simulator as the dynamics, the checkpoint's encoder and latent cost.

The oracle (``oracle.py``) scores a candidate by its true outcome's STATE distance to the goal,
so it measures the planner alone. This agent scores the same true outcome the way a world
model's planner has to: the candidate's final frame (or, with ``cost_over="min"``, each block's
last frame) is rendered from the simulated state, encoded by the checkpoint's encoder, and
compared with the goal image's latents by the same ``LatentCost`` WaG is planned with. It is
what a perfect predictor would reach with our encoder and cost: the gap from it to the oracle
is the encoder's and the cost's, the gap from WaG to it the predictor's.

Privileged like the oracle (it receives the simulator snapshots, never the goal's state: the
goal is its image and proprio, as for every latent planner).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from envs.render import PushTRenderer
from wag_plan.evaluation.agents.latent import LatentPlanningAgent, PlannerFactory, Proposal
from wag_plan.evaluation.agents.oracle import SimulatorPool
from wag_plan.evaluation.config import ProtocolConfig, RuntimeConfig
from wag_plan.evaluation.episodes import PROPRIO_FROM_STATE
from wag_plan.evaluation.protocol import LatentState, LatentWorldModel, PlanRequest, PrivilegedPlanRequest
from wag_plan.evaluation.world_model.costs import LatentCost


class TrueDynamicsLatentAgent(LatentPlanningAgent):
    """``LatentPlanningAgent`` whose rollouts are the simulator's, rendered and encoded.

    model: the checkpoint's latent model; only its encoder and action normalisation are used
    (never its predictor). render_size, with_target: the episode bundle's render settings, so
    a simulated frame looks like an observed one.
    """

    privileged = True

    def __init__(self, model: LatentWorldModel, planner_factory: PlannerFactory, cost: LatentCost,
                 protocol: ProtocolConfig, render_size: int, with_target: bool = True,
                 runtime: RuntimeConfig = RuntimeConfig(), proposal: Proposal | None = None) -> None:
        super().__init__(model, planner_factory, cost, protocol, runtime, name="oracle-latent", proposal=proposal)
        if self.observes_state:
            raise ValueError("--model oracle-latent renders and encodes frames; the checkpoint's state encoder "
                             "reads no frames (use --model oracle for the state cost)")
        self.renderer = PushTRenderer(render_size, with_target=with_target)
        self.pool = SimulatorPool(runtime.workers)
        self._snapshots: np.ndarray | None = None

    def plan(self, request: PlanRequest, plan_index: int) -> np.ndarray:
        if not isinstance(request, PrivilegedPlanRequest):
            raise TypeError("the latent oracle needs a PrivilegedPlanRequest (the loop gives one to privileged agents)")
        self._snapshots = np.asarray(request.sim_state, dtype=np.float64)
        try:
            return super().plan(request, plan_index)
        finally:
            self._snapshots = None

    def encode_states(self, states: np.ndarray) -> LatentState:
        """(B, T, 7) observation states -> latents (B, T, ...) of their rendered frames and proprio."""
        b, t = states.shape[:2]
        flat = states.reshape(b * t, -1)
        frames = np.stack([self.renderer.frame(s) for s in flat])
        pixels = frames.reshape(b, t, *frames.shape[1:])
        proprio = states[..., list(PROPRIO_FROM_STATE)].astype(np.float32)
        return self.model.encode(pixels, proprio)

    def cost_fn(self, history: LatentState, hist_actions: Tensor, goal: LatentState,
                blocks: np.ndarray | None = None) -> Callable[[Tensor], Tensor]:
        """The planner's cost for the request being planned: ``true_cost_fn`` from its snapshots
        (the history is not needed: the simulator starts from the current state)."""
        if self._snapshots is None:
            raise RuntimeError("cost_fn of the latent oracle is built inside plan(), which holds the snapshots")
        return self.true_cost_fn(self._snapshots, goal, blocks)

    def true_cost_fn(self, snapshots: np.ndarray, goal: LatentState,
                     blocks: np.ndarray | None = None) -> Callable[[Tensor], Tensor]:
        """``actions (P, N, H, A) z-scored -> (P, N)``: the latent cost against ``goal`` (slots (P, S, D),
        proprio (P, 4)) of each candidate's simulated frames from ``snapshots`` (P, 10): the last
        block's end, or every block's end with ``cost_over="min"``; only the first ``blocks[i]``
        blocks of problem i when given."""
        f = self.protocol.frameskip
        every_block = not self.cost.reads_last_step_only

        def cost(actions: Tensor) -> Tensor:
            p, n, h, _ = actions.shape
            rel = self.model.denormalize_actions(actions.detach()).reshape(p, n, h * f, 2)
            lengths = np.full(p, h, dtype=np.int64) if blocks is None else np.asarray(blocks, dtype=np.int64)
            out = torch.empty(p, n, dtype=torch.float32)
            for length in np.unique(lengths):
                ix = np.flatnonzero(lengths == length)
                states = self.pool.states(snapshots[ix], rel[ix, :, :length * f], every_block)
                if every_block:
                    states = states[:, :, f - 1::f]  # each block's last env step: (P', N, length, 7)
                latents = self.encode_states(states.reshape(len(ix) * n, *states.shape[2:]))
                target = LatentState(goal.slots[ix].repeat_interleave(n, dim=0),
                                     goal.proprio[ix].repeat_interleave(n, dim=0))
                out[ix] = self.cost.of_rollout(latents, target).reshape(len(ix), n).cpu()
            return out.to(actions.device)

        return cost

    def close(self) -> None:
        self.pool.close()
