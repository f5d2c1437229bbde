"""Collection speed of one core: expert episodes (with rendering) per second.

    python benchmarks/collect_speed.py [EPISODES]

Prints env steps per CPU-second and wall-second of ``run_episode`` with the default
collect config, and the extrapolated wall time of the default dataset on 2 workers.
"""

from __future__ import annotations

import sys
import time

from wag_plan.data.collect import CollectConfig, run_episode


def main(episodes: int = 8) -> None:
    cfg = CollectConfig()
    wall, cpu = time.perf_counter(), time.process_time()
    for i in range(episodes):
        run_episode(cfg, "train", 10_000 + i)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    steps = episodes * cfg.episode_steps
    total = (cfg.episodes + cfg.val_episodes) * cfg.episode_steps
    print(f"{steps} steps: {steps / cpu:.0f} steps per CPU-second, {steps / wall:.0f} per wall-second; "
          f"default dataset ({total} steps) on 2 free cores: ~{total / (2 * steps / cpu) / 60:.1f} min")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 8)
