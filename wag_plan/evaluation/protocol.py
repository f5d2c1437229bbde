"""The narrow interfaces between the evaluation loop, the planning agents and world models.

Information flow is enforced by types, not by convention:

* The loop hands an agent a :class:`PlanRequest` and nothing else. A request
  holds only numpy arrays of observations (pixels, proprio, the executed
  actions) and the goal's image and proprio; its constructor refuses anything
  that is not a plain numeric array, so an env, a world or a callback cannot
  ride along. ``state`` fields are filled only for agents that declare
  ``observes_state`` (the state-encoder upper-bound ablation), and the
  simulator snapshot only for agents that declare ``privileged`` (the oracle).
* World models implement :class:`LatentWorldModel`, which sees arrays and
  tensors only; the latent agent never touches the env.
* During ``agent.plan`` the loop locks its envs (see ``loop.GuardedEnv``): any
  read of the simulator from anywhere raises :class:`PlanningLeakError`.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor


class PlanningLeakError(RuntimeError):
    """The simulator was read, or privileged data requested, while a non-privileged agent planned."""


def _check_array(name: str, value: object, ndim: int | None = None) -> None:
    if not isinstance(value, np.ndarray) or value.dtype == object or not (
            np.issubdtype(value.dtype, np.number) or value.dtype == np.bool_):
        raise TypeError(f"PlanRequest.{name} must be a numeric numpy array, got {type(value).__name__}")
    if ndim is not None and value.ndim != ndim:
        raise ValueError(f"PlanRequest.{name} must have {ndim} dims, got shape {value.shape}")


@dataclass(frozen=True)
class PlanRequest:
    """Everything a non-privileged agent may know when it plans, for ``n`` episodes at once.

    history_pixels:  (n, T_h, H, W, 3) uint8 observed frames, oldest first, frameskip apart.
    history_proprio: (n, T_h, 4) float32 agent x, y, vx, vy (raw, not z-scored).
    history_actions: (n, T_h - 1, frameskip, 2) float32 relative actions executed between them.
    goal_pixels:     (n, H, W, 3) uint8 the goal image.
    goal_proprio:    (n, 4) float32 the goal's proprio.
    problem_ids:     (n,) int64 episode indices within the seed (names random streams only).
    steps_left:      (n,) int64 env steps left in each episode's budget.
    history_state / goal_state: (n, T_h, 7) / (n, 7) observation states, ONLY for agents with
        ``observes_state`` (state-encoder ablation); None otherwise.
    """

    history_pixels: np.ndarray
    history_proprio: np.ndarray
    history_actions: np.ndarray
    goal_pixels: np.ndarray
    goal_proprio: np.ndarray
    problem_ids: np.ndarray
    steps_left: np.ndarray
    history_state: np.ndarray | None = None
    goal_state: np.ndarray | None = None

    def __post_init__(self) -> None:
        dims = {"history_pixels": 5, "history_proprio": 3, "history_actions": 4, "goal_pixels": 4,
                "goal_proprio": 2, "problem_ids": 1, "steps_left": 1, "history_state": 3, "goal_state": 2}
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None and f.name in ("history_state", "goal_state"):
                continue
            _check_array(f.name, value, dims.get(f.name))
        n = self.history_pixels.shape[0]
        for f in fields(self):
            value = getattr(self, f.name)
            if value is not None and value.shape[0] != n:
                raise ValueError(f"PlanRequest.{f.name} has {value.shape[0]} rows, expected {n}")

    @property
    def n(self) -> int:
        return int(self.history_pixels.shape[0])


@dataclass(frozen=True)
class PrivilegedPlanRequest(PlanRequest):
    """A :class:`PlanRequest` plus the simulator: only for agents with ``privileged = True``.

    sim_state: (n, 10) exact snapshots of the current states; true_goal_state: (n, 7) goal states
    (observation layout, angle wrapped).
    """

    sim_state: np.ndarray | None = None
    true_goal_state: np.ndarray | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_array("sim_state", self.sim_state, 2)
        _check_array("true_goal_state", self.true_goal_state, 2)

    def observations_only(self) -> PlanRequest:
        """The same request without the simulator, for a non-privileged helper of the oracle."""
        return PlanRequest(**{f.name: getattr(self, f.name) for f in fields(PlanRequest)})


@runtime_checkable
class Agent(Protocol):
    """Plans ``n`` episodes at once from a request; returns relative env actions.

    name:            shown in reports.
    privileged:      True only for the oracle: it receives a :class:`PrivilegedPlanRequest`.
    observes_state:  True when the agent's observations are states (state-encoder ablation).
    """

    name: str
    privileged: bool
    observes_state: bool

    def reset(self, seed: int) -> None:
        """Start a new evaluation seed: reset every random stream from ``seed``."""
        ...

    def plan(self, request: PlanRequest, plan_index: int) -> np.ndarray:
        """-> (n, steps, 2) relative env actions; the loop executes the first
        ``min(ProtocolConfig.steps_executed, steps_left)`` of them (all ``horizon * frameskip``
        unless ``execute_blocks`` closes the loop)."""
        ...


@dataclass(frozen=True)
class LatentState:
    """Latent states of a batch. slots: (B, [T,] S, D); proprio: (B, [T,] 4) z-scored."""

    slots: Tensor
    proprio: Tensor

    def take_time(self, t: int) -> "LatentState":
        """One time step of a (B, T, ...) state -> (B, ...)."""
        return LatentState(self.slots[:, t], self.proprio[:, t])

    def clone(self) -> "LatentState":
        return LatentState(self.slots.clone(), self.proprio.clone())


@runtime_checkable
class LatentWorldModel(Protocol):
    """An encoder + predictor pair seen through arrays and tensors only.

    history_len / frameskip / action_dim: what the predictor was trained with (T_h, f, 2 f).
    observes_state: the encoder reads states rather than pixels (the upper-bound ablation).
    device: where tensors live.
    A model may also offer ``member_rollouts`` (same arguments, a list of predictions): the latent
    agent then scores each and averages the costs (``evaluation.world_model.ensemble.EnsembleModel``).
    """

    history_len: int
    frameskip: int
    action_dim: int
    observes_state: bool
    device: torch.device

    def encode(self, pixels: np.ndarray, proprio: np.ndarray, state: np.ndarray | None = None) -> LatentState:
        """pixels (B, T, H, W, 3) uint8, proprio (B, T, 4) raw, state (B, T, 7) or None
        -> LatentState with slots (B, T, S, D) and z-scored proprio (B, T, 4)."""
        ...

    def normalize_actions(self, blocks: np.ndarray) -> Tensor:
        """Raw relative action blocks (..., frameskip, 2) -> z-scored tokens (..., 2 f)."""
        ...

    def denormalize_actions(self, tokens: Tensor) -> np.ndarray:
        """z-scored tokens (..., 2 f) -> raw relative actions (..., frameskip, 2) float64."""
        ...

    def rollout(self, history: LatentState, history_actions: Tensor, candidates: Tensor,
                final_only: bool = False) -> LatentState:
        """history (B, T_h, ...), history_actions (B, T_h - 1, 2 f) z-scored, candidates (B, H, 2 f)
        z-scored -> predicted LatentState (B, H, ...) (step k after candidate block k).
        ``final_only``: the caller reads only step H; a model may then return (B, 1, ...) and skip
        the read-out of the others (returning all H is also correct)."""
        ...


__all__ = ["PlanningLeakError", "PlanRequest", "PrivilegedPlanRequest", "Agent", "LatentState",
           "LatentWorldModel"]
