"""Regenerate ``pusht_reference.npz``: trajectories of gym-pusht, the reference PushT world.

Not part of the test suite (it needs gym-pusht, which pins pymunk < 7 and pulls
pygame). Run it in a separate virtual environment:

    python -m venv /tmp/gympusht && /tmp/gympusht/bin/pip install gym-pusht
    SDL_VIDEODRIVER=dummy /tmp/gympusht/bin/python tests/golden/make_golden.py

Each trajectory starts from ``reset(options={"reset_to_state": start})`` and
applies absolute PD targets chosen by a scripted pusher; the targets are stored,
so the replay does not depend on the pusher. Three pushers:

- "face": every 10 steps picks a point 30 px beyond one flat face of the T
  (the crossbar's top or the stem's foot) at a random offset and holds it, so
  one shape pair is in contact while the block translates and rotates (until,
  in some episodes, the block reaches a wall or the agent slides to a corner);
- "noisy": aims behind the block with noise, touches both boxes of the T at
  once, shoves the block into walls and leaves the arena through a wall;
- "wander": the block starts overlapping a wall and is pushed out by the
  solver alone while the agent wanders about far from it (one wall pair).

Per step we record how many shape pairs touched at most during a substep
(``max_pairs``): pymunk >= 7.4 orders simultaneous contact pairs differently in
its solver, so it can only be compared with the reference while that is <= 1.
Also stored: the random starts of ``reset(seed=s)``, which pin the use of
``np_random``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
import gym_pusht  # noqa: E402,F401  (registers gym_pusht/PushT-v0)

N_STEPS = 120
# (start state, pusher, pusher parameter)
EPISODES = [
    ([256.0, 400.0, 256.0, 300.0, 0.0], "noisy", 0),    # the reference's default layout
    ([100.0, 120.0, 230.0, 260.0, 1.0], "noisy", 1),
    ([400.0, 300.0, 330.0, 200.0, 4.2], "noisy", 2),
    ([60.0, 450.0, 150.0, 420.0, -2.5], "noisy", 3),    # near the walls; the agent then exits the arena
    ([0.0, 10.0, 20.0, 30.0, 1.0], "noisy", 4),         # the documented legacy example, block on the walls
    ([300.0, 80.0, 250.0, 250.0, 0.785398], "noisy", 5),
    ([230.0, 150.0, 250.0, 200.0, 0.3], "face", 0),      # crossbar top
    ([250.0, 420.0, 260.0, 210.0, 0.2], "face", 1),      # stem foot
    ([150.0, 300.0, 240.0, 250.0, 2.0], "face", 0),
    ([330.0, 330.0, 250.0, 230.0, 3.6], "face", 1),
    ([400.0, 400.0, 12.0, 250.0, 1.2], "wander", 0),     # block stuck in the left wall, agent away
    ([100.0, 400.0, 300.0, 8.0, 0.2], "wander", 1),      # block stuck in the top wall
]
SEEDS = (0, 1, 2, 3, 42)

# Faces in the block's local frame: (a point on the face, inward normal, half width usable).
FACES = [((0.0, 0.0), (0.0, 1.0), 45.0),      # crossbar top (y = 0), pushed towards +y
         ((0.0, 120.0), (0.0, -1.0), 8.0)]    # stem foot (y = 120), pushed towards -y


def count_contact_pairs(inner: gym.Env) -> list[int]:
    """Record, for every physics substep after this call, how many shape pairs were in contact."""
    counts: list[int] = []
    handler, space = inner.collision_handeler, inner.space
    step, count_points = space.step, handler.post_solve
    current = [0]

    def post_solve(arbiter, space_, data):
        current[0] += 1
        return count_points(arbiter, space_, data)

    def counting_step(dt: float) -> None:
        current[0] = 0
        step(dt)
        counts.append(current[0])

    handler.post_solve = post_solve
    space.step = counting_step
    return counts


def face_target(inner: gym.Env, t: int, face: int, rng: np.random.Generator, held: list) -> np.ndarray:
    """Every 10 steps pick a point 30 px beyond the face at a random offset and hold it (world frame)."""
    point, normal, half = FACES[face]
    point, normal = np.array(point), np.array(normal)
    along = np.array([normal[1], -normal[0]])
    if t % 10 == 0:
        local = point + rng.uniform(-half, half) * along + 30.0 * normal
        held[:] = list(inner.block.local_to_world(tuple(local)))
    return np.array(held)


def noisy_target(inner: gym.Env, t: int, index: int, rng: np.random.Generator) -> np.ndarray:
    agent = np.array(inner.agent.position)
    if index == 3 and t > 80:
        return np.array([-40.0, 560.0])  # leave the arena through the wall (kinematic agent)
    if t % 40 < 30:
        # Aim 40 px "behind" the block's centre of gravity along a slowly turning direction.
        direction = np.array([np.cos(0.05 * t + index), np.sin(0.05 * t + index)])
        cog = np.array(inner.block.local_to_world((0, 45)))
        return cog - 40.0 * direction + 25.0 * (cog - agent) / max(1.0, np.linalg.norm(cog - agent))
    return agent + rng.normal(0.0, 60.0, 2)


def record(env: gym.Env, start: list[float], pusher: str, param: int, rng: np.random.Generator) -> dict:
    """Run one episode of gym-pusht and record everything the golden test compares."""
    obs, info = env.reset(options={"reset_to_state": start})
    inner = env.unwrapped
    pairs = count_contact_pairs(inner)
    rows = {"obs": [obs], "agent_vel": [np.array(inner.agent.velocity)],
            "block_angle_raw": [inner.block.angle], "coverage": [inner._get_coverage()]}
    max_pairs, actions, held = [0], [], []
    for t in range(N_STEPS):
        if pusher == "face":
            target = face_target(inner, t, param, rng, held)
        elif pusher == "wander":
            target = np.array([380.0, 330.0] if param == 0 else [330.0, 380.0]) + rng.normal(0.0, 60.0, 2)
        else:
            target = noisy_target(inner, t, param, rng) + rng.normal(0.0, 5.0, 2)
        target = np.round(target, 3)
        actions.append(target)
        pairs.clear()
        obs, _, _, _, info = env.step(target)
        max_pairs.append(max(pairs, default=0))
        rows["obs"].append(obs)
        rows["agent_vel"].append(np.array(inner.agent.velocity))
        rows["block_angle_raw"].append(inner.block.angle)
        rows["coverage"].append(info["coverage"])
    out = {k: np.asarray(v, dtype=np.float64) for k, v in rows.items()}
    out["max_pairs"] = np.asarray(max_pairs, dtype=np.int64)
    out["actions"] = np.asarray(actions, dtype=np.float64)
    return out


def main(path: Path) -> None:
    import pymunk

    env = gym.make("gym_pusht/PushT-v0", obs_type="state", disable_env_checker=True)
    rng = np.random.default_rng(2024)
    episodes = [record(env, start, pusher, param, rng) for start, pusher, param in EPISODES]
    seeded = np.array([env.reset(seed=s)[0] for s in SEEDS])
    data = {
        "starts": np.array([e[0] for e in EPISODES], dtype=np.float64),
        "seeds": np.array(SEEDS),
        "seeded_starts": seeded,
        "pymunk_version": np.array(pymunk.version),
    }
    for key in episodes[0]:
        data[key] = np.stack([e[key] for e in episodes])
    np.savez_compressed(path, **data)
    for i, (e, (_, pusher, _)) in enumerate(zip(episodes, EPISODES)):
        moved = np.abs(np.diff(e["obs"][:, 2:4], axis=0)).sum()
        turned = np.abs(np.diff(e["block_angle_raw"])).sum()
        print(f"{i} {pusher:5s} contact steps {(e['max_pairs'] >= 1).sum():3d}  max pairs {e['max_pairs'].max()}  "
              f"block path {moved:6.1f} px  turned {turned:4.2f} rad")
    print(f"wrote {path}: {len(EPISODES)} trajectories x {N_STEPS} steps, pymunk {pymunk.version}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).with_name("pusht_reference.npz"))
