"""The evaluation loop: run one seed's episodes in lockstep, plan in one batch, record outcomes.

Each episode's env is restored to its recorded start snapshot exactly and its
goal is set, so that the env's own criterion (20 px over agent + block
positions, pi/9 on the block angle) decides success; success at ANY step of
the budget counts, step 0 included (the start already at the goal, reported as
``trivial``). An episode stops at its first success. All unfinished episodes
are planned together in one ``agent.plan`` call, and the whole plan
(``horizon * frameskip`` env steps) is executed before replanning, unless
``ProtocolConfig.execute_blocks`` asks for a closed loop (fewer blocks per plan).

History padding at an episode's start: the model wants ``history_len`` frames
``frameskip`` apart, but only the start frame exists. Missing frames repeat
the start frame (pixels, proprio, state) and missing actions are the zero
RELATIVE action (PD target = the agent's position, i.e. "the agent stood
still"), which the model then z-scores with its own statistics. The second
plan (after 25 executed steps) always sees a full, real history.

Actions: the env clips an action outside its space ``Box(-1, 1)`` into it. The
trace keeps the EXECUTED (clipped) actions, so that the model's history and a
recording (``evaluate --record``, training data) hold what the env did, and
counts per episode the executed steps whose action the agent sent outside the
space (``actions_outside_space`` in results.json). The planning agents search
inside the space (``agents.token_bounds``), so for them it stays 0 unless their
search leaves it; the proposal policy alone, the random baseline or an outside
agent may exceed it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

from envs import PushTEnv
from envs.geometry import goal_errors, is_goal_reached
from wag_plan.evaluation.config import ProtocolConfig
from wag_plan.evaluation.episodes import PROPRIO_FROM_STATE, EvalEpisode, observation_state
from wag_plan.evaluation.protocol import Agent, PlanningLeakError, PlanRequest, PrivilegedPlanRequest


class _Locked:
    """Stands in for the simulator while an agent plans: every touch raises."""

    def __init__(self, what: str) -> None:
        object.__setattr__(self, "_what", what)

    def __getattr__(self, name: str) -> Any:
        raise PlanningLeakError(f"the {object.__getattribute__(self, '_what')} was read ({name!r}) "
                                "while the agent was planning")

    def __setattr__(self, name: str, value: Any) -> None:
        self.__getattr__(name)

    def __array__(self, *args: Any, **kwargs: Any) -> Any:
        self.__getattr__("__array__")

    def __getitem__(self, key: Any) -> Any:
        self.__getattr__("__getitem__")


class GuardedEnv:
    """The loop's only handle on one PushT env.

    While :meth:`locked` is active the env's world and goal are swapped for
    sentinels, so that ANY read of the simulator (through this wrapper, or
    through a stray reference to the raw env, even one dug out of the garbage
    collector) raises :class:`PlanningLeakError` instead of leaking state into
    planning.
    """

    def __init__(self, render_size: int, with_target: bool) -> None:
        self._env = PushTEnv(obs_type="dict", action_mode="relative", render_size=render_size,
                             with_target=with_target)
        self._saved: tuple[Any, Any] | None = None

    def _check(self) -> None:
        if self._saved is not None:
            raise PlanningLeakError("the environment was used while the agent was planning")

    def reset(self, sim_state: np.ndarray, goal_state: np.ndarray) -> dict[str, np.ndarray]:
        self._check()
        obs, _ = self._env.reset(options={"sim_state": sim_state, "goal_state": goal_state})
        return obs

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        self._check()
        obs, _, _, _, info = self._env.step(np.asarray(action, dtype=np.float64))
        return obs, info

    def snapshot(self) -> np.ndarray:
        self._check()
        return self._env.get_state()

    def render_state(self, state: np.ndarray) -> np.ndarray:
        self._check()
        return self._env.render_state(state)

    @contextmanager
    def locked(self) -> Iterator[None]:
        self._check()
        self._saved = (self._env.world, self._env.goal_state)
        self._env.world = _Locked("simulator")  # type: ignore[assignment]
        self._env.goal_state = _Locked("goal state")  # type: ignore[assignment]
        try:
            yield
        finally:
            self._env.world, self._env.goal_state = self._saved
            self._saved = None


@contextmanager
def all_locked(envs: Sequence[GuardedEnv]) -> Iterator[None]:
    locked: list[Any] = []
    try:
        for env in envs:
            cm = env.locked()
            cm.__enter__()
            locked.append(cm)
        yield
    finally:
        for cm in reversed(locked):
            cm.__exit__(None, None, None)


@dataclass
class EpisodeTrace:
    """What the loop observed in one episode (kept for records and videos).

    pixels (T+1, H, W, 3), proprio (T+1, 4), state (T+1, 7), actions (T, 2); T = steps executed.
    actions are the executed ones (the env's ``info["action_executed"]``: clipped into its space).
    plans: the relative actions (steps, 2) returned by each plan, as returned; plan_steps: the
    step each began. actions_outside_space: executed steps whose action was outside the space.
    """

    pixels: list[np.ndarray]
    proprio: list[np.ndarray]
    state: list[np.ndarray]
    actions: list[np.ndarray]
    plans: list[np.ndarray]
    plan_steps: list[int]
    success_step: int | None = None
    pos_error: float = float("nan")
    angle_error: float = float("nan")
    min_pos_error: float = float("inf")
    actions_outside_space: int = 0


@dataclass(frozen=True)
class SeedOutcome:
    episodes: list[EvalEpisode]
    traces: list[EpisodeTrace]
    goal_pixels: np.ndarray  # (n, H, W, 3)
    plan_seconds: list[float]  # one entry per batched plan call
    plans_per_call: list[int]  # episodes planned in each call
    wall_seconds: float


def _history_indices(t: int, history_len: int, frameskip: int) -> np.ndarray:
    """Env-step times of the history frames at time t, oldest first (may be negative)."""
    return t - frameskip * np.arange(history_len - 1, -1, -1)


def build_request(traces: Sequence[EpisodeTrace], ids: Sequence[int], t: int, protocol: ProtocolConfig,
                  goal_pixels: np.ndarray, goal_states: np.ndarray, budget_left: int,
                  with_state: bool) -> PlanRequest:
    """The observation-only request for the episodes ``ids`` at env step ``t`` (see module doc)."""
    f, th = protocol.frameskip, protocol.history_len
    times = _history_indices(t, th, f)
    frame_idx = np.maximum(times, 0)
    hp, hq, hs, ha = [], [], [], []
    for i in ids:
        tr = traces[i]
        hp.append(np.stack([tr.pixels[k] for k in frame_idx]))
        hq.append(np.stack([tr.proprio[k] for k in frame_idx]))
        hs.append(np.stack([tr.state[k] for k in frame_idx]))
        blocks = np.zeros((th - 1, f, 2), dtype=np.float32)
        for j in range(th - 1):
            for u in range(f):
                step = int(times[j]) + u
                if step >= 0:  # before the start: the agent stood still (zero relative action)
                    blocks[j, u] = tr.actions[step]
        ha.append(blocks)
    ids_arr = np.asarray(ids, dtype=np.int64)
    goal_state = goal_states[ids_arr].astype(np.float32)
    return PlanRequest(
        history_pixels=np.stack(hp), history_proprio=np.stack(hq).astype(np.float32),
        history_actions=np.stack(ha), goal_pixels=goal_pixels[ids_arr],
        goal_proprio=goal_state[:, list(PROPRIO_FROM_STATE)].copy(), problem_ids=ids_arr,
        steps_left=np.full(len(ids), budget_left, dtype=np.int64),
        history_state=np.stack(hs).astype(np.float32) if with_state else None,
        goal_state=goal_state if with_state else None)


def run_seed(episodes: Sequence[EvalEpisode], agent: Agent, protocol: ProtocolConfig, render_size: int,
             with_target: bool = True, seed: int = 0,
             on_step: Callable[[int, int], None] | None = None, run_past_success: bool = False) -> SeedOutcome:
    """Evaluate ``episodes`` with ``agent``. ``on_step(steps_done, successes)`` reports progress.

    An episode stops at its success (the protocol's). ``run_past_success`` plans and acts on to the
    step budget instead, so that its recording (``evaluate --record``) holds the whole budget; the
    success still counts at its first step, and the final errors become those of the last step."""
    t0 = time.perf_counter()
    n = len(episodes)
    envs = [GuardedEnv(render_size, with_target) for _ in range(n)]
    goal_states = np.stack([e.goal_state for e in episodes])  # (n, 7)
    goal_pixels = np.stack([envs[0].render_state(g) for g in goal_states])
    traces: list[EpisodeTrace] = []
    for env, ep in zip(envs, episodes):
        obs = env.reset(ep.start_sim, ep.goal_state)
        tr = EpisodeTrace([obs["pixels"]], [obs["proprio"]], [obs["state"].astype(np.float64)], [], [], [])
        pos, ang = goal_errors(observation_state(ep.start_sim), ep.goal_state)
        tr.pos_error, tr.angle_error, tr.min_pos_error = float(pos), float(ang), float(pos)
        if is_goal_reached(observation_state(ep.start_sim), ep.goal_state):
            tr.success_step = 0
        traces.append(tr)
    agent.reset(seed)
    plan_seconds: list[float] = []
    plans_per_call: list[int] = []
    t = 0
    for plan_index in range(protocol.n_plans):
        active = [i for i in range(n) if run_past_success or traces[i].success_step is None]
        if not active:
            break
        left = protocol.budget_steps - t
        request = build_request(traces, active, t, protocol, goal_pixels, goal_states, left, agent.observes_state)
        if agent.privileged:
            # The oracle alone is given the simulator: snapshots are read BEFORE the envs lock.
            request = PrivilegedPlanRequest(**vars(request),
                                            sim_state=np.stack([envs[i].snapshot() for i in active]),
                                            true_goal_state=goal_states[np.asarray(active)])
        tp = time.perf_counter()
        with all_locked(envs):
            actions = np.asarray(agent.plan(request, plan_index), dtype=np.float64)
        plan_seconds.append(time.perf_counter() - tp)
        plans_per_call.append(len(active))
        n_exec = min(protocol.steps_executed, left)
        if actions.shape[0] != len(active) or actions.shape[1] < n_exec or actions.shape[2:] != (2,):
            raise ValueError(f"agent {agent.name} returned actions of shape {actions.shape}, "
                             f"expected ({len(active)}, >={n_exec}, 2)")
        for row, i in enumerate(active):
            traces[i].plans.append(actions[row, :n_exec].astype(np.float32))
            traces[i].plan_steps.append(t)
        for k in range(n_exec):
            for row, i in enumerate(active):
                tr = traces[i]
                if tr.success_step is not None and not run_past_success:
                    continue
                obs, info = envs[i].step(actions[row, k])
                tr.pixels.append(obs["pixels"])
                tr.proprio.append(obs["proprio"])
                tr.state.append(obs["state"].astype(np.float64))
                # What the env executed (clipped into its space): the model's history and any
                # recording must see the actions that moved the world.
                tr.actions.append(info["action_executed"].astype(np.float32))
                tr.actions_outside_space += int(info["action_clipped"])
                tr.pos_error, tr.angle_error = info["pos_error"], info["angle_error"]
                tr.min_pos_error = min(tr.min_pos_error, tr.pos_error)
                if info["is_success"] and tr.success_step is None:
                    tr.success_step = t + k + 1
            if on_step is not None:
                on_step(t + k + 1, sum(tr.success_step is not None for tr in traces))
        t += n_exec
    return SeedOutcome(list(episodes), traces, goal_pixels, plan_seconds, plans_per_call,
                       time.perf_counter() - t0)
