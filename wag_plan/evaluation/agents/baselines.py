"""The model-free lower bounds: zero actions (noop) and random actions (random)."""

from __future__ import annotations

import numpy as np

from wag_plan.evaluation.config import ProtocolConfig
from wag_plan.evaluation.protocol import PlanRequest


class NoopAgent:
    """Zero relative actions: the PD target is the agent's own position (a lower bound)."""

    name = "noop"
    privileged = False
    observes_state = False

    def __init__(self, protocol: ProtocolConfig) -> None:
        self.steps = protocol.steps_per_plan

    def reset(self, seed: int) -> None:
        pass

    def plan(self, request: PlanRequest, plan_index: int) -> np.ndarray:
        return np.zeros((request.n, self.steps, 2))


class RandomAgent:
    """Random relative actions drawn from the data's action statistics, N(mean, std) per step.

    The same draw for an episode whichever other episodes share its batch: the
    stream is named by (seed, plan index, episode index).
    """

    name = "random"
    privileged = False
    observes_state = False

    def __init__(self, protocol: ProtocolConfig, action_mean: np.ndarray, action_std: np.ndarray) -> None:
        self.steps = protocol.steps_per_plan
        self.mean = np.asarray(action_mean, dtype=np.float64).reshape(2)
        self.std = np.asarray(action_std, dtype=np.float64).reshape(2)
        self.seed = 0

    def reset(self, seed: int) -> None:
        self.seed = int(seed)

    def plan(self, request: PlanRequest, plan_index: int) -> np.ndarray:
        out = np.empty((request.n, self.steps, 2))
        for row, pid in enumerate(request.problem_ids):
            rng = np.random.default_rng([self.seed, plan_index, int(pid)])
            out[row] = self.mean + self.std * rng.standard_normal((self.steps, 2))
        return out
