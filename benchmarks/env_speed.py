"""PushT env speed on one CPU core: ours against a naive baseline, in the same run.

    python benchmarks/env_speed.py [--steps 3000] [--repeats 5] [--json FILE]
                                   [--reference-python /tmp/gympusht/bin/python]

Rows (steps per second, median over interleaved repeats; measured per CPU
second of this process, which stays meaningful when other jobs share the
machine, with the wall-clock rate beside it):

- ``ours (gym.make)``: ``gymnasium.make("wag_plan/PushT-v0")``, wrappers included
  (TimeLimit, OrderEnforcing, PassiveEnvChecker), as users run it;
- ``ours (PushTEnv)``: the bare class, so the difference is the wrapper overhead;
- ``ours, no coverage``: the bare class with the goal-zone coverage stubbed out
  (what the per-step coverage still costs);
- ``naive loop``: the same pymunk world stepped the straightforward way, as
  gym-pusht does: Vec2d arithmetic for the PD control, numpy polygon clipping
  for the coverage every step, and for pixels a full 512 x 512 drawing resized
  down (the reference's pipeline, with OpenCV instead of pygame);
- ``gym-pusht`` (only with ``--reference-python``): the real reference env run
  in that interpreter (it needs pymunk < 7 and pygame, so it lives in its own
  virtual environment).

Columns: state-only observations, 64 x 64 and 96 x 96 pixel observations. All
envs use the same relative actions (targets = agent + 100 x U(-0.3, 0.3)^2) from
the same seed; episodes are reset when they end or after 300 steps.
"""

from __future__ import annotations

import os

# One core: pin the process and keep every library single-threaded (set before numpy loads).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Callable  # noqa: E402

# Import the repository's envs even when run from elsewhere (or with a stale editable install).
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402
import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pymunk  # noqa: E402
from pymunk import Vec2d  # noqa: E402

warnings.filterwarnings("ignore", message="pymunk .* orders simultaneous contacts")
import envs  # noqa: E402
from envs import geometry, pusht_env, render  # noqa: E402
from envs.physics import K_P, K_V, SIM_DT, SUBSTEPS, PushTWorld  # noqa: E402

MODES = (("state", 0), ("pixels", 64), ("pixels", 96))
ACTION_SCALE = 0.3
EPISODE_STEPS = 300  # the registered TimeLimit


# --- the naive baseline --------------------------------------------------------------------------
def _clip_numpy(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman over numpy vertex arrays: the straightforward way."""
    orient = np.sign((clip[1, 0] - clip[0, 0]) * (clip[2, 1] - clip[1, 1])
                     - (clip[1, 1] - clip[0, 1]) * (clip[2, 0] - clip[1, 0]))
    poly = list(subject)
    for a, b in zip(clip, np.roll(clip, -1, axis=0)):
        edge = b - a
        inputs, poly = poly, []

        def side(p: np.ndarray) -> float:
            return orient * (edge[0] * (p[1] - a[1]) - edge[1] * (p[0] - a[0]))

        for j, p in enumerate(inputs):
            q = inputs[j - 1]
            sp, sq = side(p), side(q)
            if sp >= 0:
                if sq < 0:
                    poly.append(q + (p - q) * (sq / (sq - sp)))
                poly.append(p)
            elif sq >= 0:
                poly.append(q + (p - q) * (sq / (sq - sp)))
        if not poly:
            return np.zeros((0, 2))
    return np.array(poly)


def _area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    return 0.5 * abs(float(np.dot(poly[:, 0], np.roll(poly[:, 1], -1)) - np.dot(poly[:, 1], np.roll(poly[:, 0], -1))))


class NaivePushT:
    """The reference world stepped without any care for speed (same physics, same numbers)."""

    def __init__(self, size: int) -> None:
        self.size = size
        self.goal = geometry.t_polygons(*geometry.GOAL_ZONE_POSE)

    def reset(self, rng: np.random.Generator) -> None:
        self.world = PushTWorld()
        self.world.set_reference_state([rng.integers(50, 450), rng.integers(50, 450), rng.integers(100, 400),
                                        rng.integers(100, 400), rng.uniform(-np.pi, np.pi)])

    def step(self, action: np.ndarray):
        agent, space = self.world.agent, self.world.space
        target = agent.position + Vec2d(*(100.0 * np.asarray(action, dtype=np.float64)))
        for _ in range(SUBSTEPS):
            acceleration = K_P * (target - agent.position) + K_V * (Vec2d(0, 0) - agent.velocity)
            agent.velocity += acceleration * SIM_DT
            space.step(SIM_DT)
        block = self.world.block
        state = np.array([*agent.position, *block.position, block.angle % (2 * np.pi), *agent.velocity])
        polys = geometry.t_polygons(*state[2:5])
        coverage = sum(_area(_clip_numpy(p, g)) for p in polys for g in self.goal) / geometry.T_AREA
        info = {"coverage": coverage, "block_pose": state[2:5].copy(), "agent_pos": state[:2].copy()}
        obs = state.astype(np.float32) if self.size == 0 else self._draw(state)
        return obs, coverage, coverage > 0.95, False, info

    def _draw(self, s: np.ndarray) -> np.ndarray:
        img = np.full((512, 512, 3), 255, np.uint8)
        cv2.fillPoly(img, [np.round(p).astype(np.int32) for p in self.goal], render.GOAL_ZONE_RGB)
        cv2.circle(img, (int(round(s[0])), int(round(s[1]))), 15, render.AGENT_RGB, -1)
        for p in geometry.t_polygons(*s[2:5]):
            q = np.round(p).astype(np.int32)
            cv2.fillPoly(img, [q], render.BLOCK_FILL_RGB)
            cv2.polylines(img, [q], True, render.BLOCK_EDGE_RGB, 4)
        return cv2.resize(img, (self.size, self.size))


# --- runners -------------------------------------------------------------------------------------
def _actions(n: int) -> np.ndarray:
    return np.random.default_rng(0).uniform(-ACTION_SCALE, ACTION_SCALE, (n, 2)).astype(np.float32)


Rates = tuple[float, float]  # (steps per CPU second, steps per wall-clock second)


def _timed(loop: Callable[[], None], n: int) -> Rates:
    wall, cpu = time.perf_counter(), time.process_time()
    loop()
    return n / (time.process_time() - cpu), n / (time.perf_counter() - wall)


def run_gym(make: Callable[[], gym.Env], actions: np.ndarray) -> Rates:
    env = make()
    env.reset(seed=0)

    def loop() -> None:
        t = 0
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            t += 1
            # Every env ends its episodes after EPISODE_STEPS (as the registered TimeLimit
            # does), so wrapped and bare envs run the very same trajectories.
            if terminated or truncated or t == EPISODE_STEPS:
                env.reset()
                t = 0
    return _timed(loop, len(actions))


def run_naive(size: int, actions: np.ndarray) -> Rates:
    env, rng = NaivePushT(size), np.random.default_rng(0)
    env.reset(rng)

    def loop() -> None:
        t = 0
        for a in actions:
            _, _, terminated, _, _ = env.step(a)
            t += 1
            if terminated or t == EPISODE_STEPS:
                env.reset(rng)
                t = 0
    return _timed(loop, len(actions))


def run_no_coverage(make: Callable[[], gym.Env], actions: np.ndarray) -> Rates:
    original = pusht_env.goal_zone_coverage
    pusht_env.goal_zone_coverage = lambda pose: 0.0
    try:
        return run_gym(make, actions)
    finally:
        pusht_env.goal_zone_coverage = original


REFERENCE_SCRIPT = r"""
import json, os, sys, time, warnings
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
warnings.filterwarnings("ignore")
import gymnasium as gym, numpy as np, gym_pusht
n, out = int(sys.argv[1]), {}
acts = np.random.default_rng(0).uniform(-0.3, 0.3, (n, 2))
for name, kw in (("state", dict(obs_type="state")), ("pixels 64", dict(obs_type="pixels", observation_width=64,
                 observation_height=64)), ("pixels 96", dict(obs_type="pixels"))):
    env = gym.make("gym_pusht/PushT-v0", disable_env_checker=True, **kw)
    env.reset(seed=0)
    inner = env.unwrapped
    wall, cpu = time.perf_counter(), time.process_time()
    t = 0
    for a in acts:
        _, _, term, trunc, _ = env.step(np.array(inner.agent.position) + 100.0 * a)
        t += 1
        if term or trunc or t == 300:
            env.reset()
            t = 0
    out[name] = [n / (time.process_time() - cpu), n / (time.perf_counter() - wall)]
print(json.dumps(out))
"""


def run_reference(python: str, steps: int, core: int | None) -> dict[str, Rates]:
    cmd = [python, "-c", REFERENCE_SCRIPT, str(steps)]
    if core is not None and Path("/usr/bin/taskset").exists():
        cmd = ["taskset", "-c", str(core)] + cmd
    result = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return {k: tuple(v) for k, v in json.loads(result.stdout.strip().splitlines()[-1]).items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=3000, help="env steps per measurement")
    parser.add_argument("--repeats", type=int, default=5, help="interleaved repeats; the median is reported")
    parser.add_argument("--json", type=Path, help="also write the results to this file")
    parser.add_argument("--reference-python", help="interpreter with gym-pusht installed, to time it too")
    args = parser.parse_args()

    core = None
    if hasattr(os, "sched_setaffinity"):
        core = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {core})
    cv2.setNumThreads(1)
    actions = _actions(args.steps)

    def make_kwargs(obs_type: str, size: int) -> dict:
        return {"obs_type": obs_type, **({"render_size": size} if size else {})}

    cases: dict[str, Callable[[str, int], Rates]] = {
        "ours (gym.make)": lambda o, s: run_gym(lambda: gym.make(envs.ENV_ID, **make_kwargs(o, s)), actions),
        "ours (PushTEnv)": lambda o, s: run_gym(lambda: envs.PushTEnv(**make_kwargs(o, s)), actions),
        "ours, no coverage": lambda o, s: run_no_coverage(lambda: envs.PushTEnv(**make_kwargs(o, s)), actions),
        "naive loop": lambda o, s: run_naive(s, actions),
    }
    columns = ["state", "pixels 64", "pixels 96"]
    samples: dict[str, dict[str, list[Rates]]] = {c: {k: [] for k in columns} for c in cases}
    for _ in range(args.repeats):  # interleaved, so slow drifts of the machine hit every case alike
        for case, fn in cases.items():
            for (obs_type, size), key in zip(MODES, columns):
                samples[case][key].append(fn(obs_type, size))
    if args.reference_python:
        ref = run_reference(args.reference_python, max(300, args.steps // 3), core)
        samples["gym-pusht"] = {k: [v] for k, v in ref.items()}
    # Median of each clock separately.
    cpu = {c: {k: statistics.median(r[0] for r in v) for k, v in m.items()} for c, m in samples.items()}
    wall = {c: {k: statistics.median(r[1] for r in v) for k, v in m.items()} for c, m in samples.items()}

    print(f"PushT env steps/s on one core (core {core}), {args.steps} steps x {args.repeats} repeats, median;")
    print("per CPU second of this process (robust when the machine is shared), wall-clock rate in brackets")
    print(f"{'':20s}" + "".join(f"{c:>26s}" for c in columns))
    base = cpu["naive loop"]
    for case in cpu:
        cells = "".join(f"{cpu[case][c]:9.0f} {cpu[case][c] / base[c]:5.1f}x [{wall[case][c]:6.0f}]" for c in columns)
        print(f"{case:20s}{cells}")
    wrapper = {c: 1e6 / cpu["ours (gym.make)"][c] - 1e6 / cpu["ours (PushTEnv)"][c] for c in columns}
    coverage = {c: 1e6 / cpu["ours (PushTEnv)"][c] - 1e6 / cpu["ours, no coverage"][c] for c in columns}
    print("wrapper overhead per step (us CPU): " + ", ".join(f"{c} {v:.1f}" for c, v in wrapper.items()))
    print("coverage cost per step (us CPU):    " + ", ".join(f"{c} {v:.1f}" for c, v in coverage.items()))
    print("x = speed relative to the naive loop in the same run. "
          "Targets: >= 5,000 steps/s state-only, >= 2,000 steps/s at 96 x 96.")
    if args.json:
        payload = {
            "steps_per_cpu_s": cpu, "steps_per_wall_s": wall, "samples_cpu_wall": samples,
            "wrapper_overhead_us": wrapper, "coverage_cost_us": coverage, "steps": args.steps,
            "repeats": args.repeats, "core": core, "load_average": os.getloadavg(),
            "python": platform.python_version(), "pymunk": pymunk.version, "numpy": np.__version__,
            "opencv": cv2.__version__, "gymnasium": gym.__version__, "machine": platform.machine(),
        }
        args.json.write_text(json.dumps(payload, indent=2))


if __name__ == "__main__":
    main()
