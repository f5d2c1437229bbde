"""Sub-commands ``collect``, ``derive``, ``import-zarr`` and ``data-stats`` (``lab expert-eval``: wag_plan.lab.expert_eval)."""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

from wag_plan.atomic_io import write_json_atomic


def _write_dataset(write: Any, cfg: Any, args: argparse.Namespace) -> tuple[int, float]:
    """Run ``collect`` or ``derive`` with the CLI's --out/--workers/--resume/--no-progress;
    returns the dataset's step count and the seconds it took."""
    start = time.time()
    meta = write(cfg, args.out, workers=args.workers, resume=args.resume, progress=not args.no_progress)
    assert meta is not None  # only max_chunks (tests) stops early
    return sum(s["steps"] for s in meta["splits"].values()), time.time() - start


def _collect(args: argparse.Namespace) -> int:
    from wag_plan.data.collect import CollectConfig, collect

    cfg = CollectConfig(episodes=args.episodes, val_episodes=args.val_episodes, episode_steps=args.episode_steps,
                        render_size=args.render_size, seed=args.seed, chunk_episodes=args.chunk_episodes,
                        store_pixels=args.store_pixels)
    steps, seconds = _write_dataset(collect, cfg, args)
    print(f"collected {cfg.episodes} train + {cfg.val_episodes} val episodes ({steps} steps, "
          f"{cfg.render_size} px) into {args.out} in {seconds:.0f} s")
    return 0


def _derive(args: argparse.Namespace) -> int:
    from wag_plan.data.derive import DeriveConfig, derive, elites_config
    from wag_plan.data.format import PushTDataset

    counts = {name: getattr(args, name) for name in ("episodes", "val_episodes", "episode_steps")
              if getattr(args, name) is not None}
    if args.kind == "elites" and counts:
        raise ValueError(f"derive --kind elites takes its episodes from --plans; drop "
                         f"{', '.join('--' + n.replace('_', '-') for n in counts)}")
    cfg = DeriveConfig(source=args.source, kind=args.kind, seed=args.seed, chunk_episodes=args.chunk_episodes,
                       render_size=PushTDataset(args.source).render_size,
                       plans=None if args.plans is None else str(args.plans), **counts)
    if cfg.kind == "elites":
        cfg = elites_config(cfg)
    steps, seconds = _write_dataset(derive, cfg, args)
    print(f"derived {cfg.episodes} train + {cfg.val_episodes} val {cfg.kind} episodes ({steps} steps) from "
          f"{args.source} into {args.out} in {seconds:.0f} s")
    return 0


def _stats(args: argparse.Namespace) -> int:
    from wag_plan.data.stats import dataset_stats, write_preview

    stats = dataset_stats(args.data)
    for key, value in stats.items():
        print(f"  {key:28s} {json.dumps(value)}")
    if args.json:
        write_json_atomic(args.json, stats)
    if args.preview:
        write_preview(args.data, args.preview)
    nontrivial, distance = stats["nontrivial_window_fraction"], stats["goal_distance_px"]
    goals = ("no episode is longer than the 25-step goal offset, so no goal statistics" if nontrivial is None else
             f"{nontrivial:.3f} of 25-step goals non-trivial, median goal distance {distance:.1f} px")
    print(f"{args.data}: {stats['episodes']} episodes, {stats['steps']} steps, {goals}")
    return 0


def _import_zarr(args: argparse.Namespace) -> int:
    from wag_plan.data.zarr_import import import_zarr

    meta = import_zarr(args.zarr, args.out, render_size=args.render_size, val_episodes=args.val_episodes,
                       progress=not args.no_progress)
    print(f"imported {args.zarr} into {args.out}: {meta['splits']}, max replay deviation "
          f"{meta['import']['max_state_deviation']:.2e}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    from wag_plan.data.collect import CollectConfig

    defaults = CollectConfig()
    p = subparsers.add_parser("collect", help="collect expert episodes into a dataset directory",
                              description="Run the noisy scripted expert and write a dataset (docs/FORMATS.md).")
    p.add_argument("--out", required=True, help="dataset directory to create")
    for name in ("episodes", "val_episodes", "episode_steps", "render_size", "seed", "chunk_episodes"):
        p.add_argument(f"--{name.replace('_', '-')}", type=int, default=getattr(defaults, name),
                       help=f"default {getattr(defaults, name)}")
    p.add_argument("--store-pixels", action="store_true",
                   help="also write the frames to pixels.npy (12 KB a frame at 64 px); by default readers draw "
                        "them from sim_state, byte for byte the same (docs/FORMATS.md)")
    p.add_argument("--workers", type=int, default=2, help="parallel processes (the data does not depend on it)")
    p.add_argument("--resume", action="store_true", help="finish an interrupted collect in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_collect)

    from wag_plan.data.derive import DERIVE_KINDS, DeriveConfig

    derived = DeriveConfig(source="")
    p = subparsers.add_parser("derive", help="episodes from a dataset's states with planner-style or noisy actions",
                              description="Restore exact snapshots of a dataset's episodes and run planner-style "
                                          "action blocks or noisy replays from them, physics only "
                                          "(wag_plan/data/derive.py); train episodes start from the source's train "
                                          "split, val from its val split. Pixels are rendered on read. Train on "
                                          "them with `wag-plan train --extra-data OUT` after `wag-plan encode`.")
    p.add_argument("--source", required=True, help="dataset directory whose states the episodes start from")
    p.add_argument("--out", required=True, help="dataset directory to create")
    p.add_argument("--kind", choices=DERIVE_KINDS, default=derived.kind,
                   help="planner: the source's first 15 steps, then CEM-style blocks; replay: the source's "
                        "actions with noise; elites: the source's 15 steps before each plan of --plans, then the "
                        f"plan (default {derived.kind})")
    p.add_argument("--plans", help="elites: the plan set `wag-plan plan-elites` wrote; it sets the episode counts "
                                   "and lengths")
    for name in ("episodes", "val_episodes", "episode_steps"):
        p.add_argument(f"--{name.replace('_', '-')}", type=int, default=None,
                       help=f"default {getattr(derived, name)} (elites: set by --plans)")
    for name in ("seed", "chunk_episodes"):
        p.add_argument(f"--{name.replace('_', '-')}", type=int, default=getattr(derived, name),
                       help=f"default {getattr(derived, name)}")
    p.add_argument("--workers", type=int, default=2, help="parallel processes (the data does not depend on it)")
    p.add_argument("--resume", action="store_true", help="finish an interrupted derive in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_derive)

    p = subparsers.add_parser("import-zarr", help="import a Diffusion Policy / LeRobot PushT zarr",
                              description="Re-simulate a PushT zarr's episodes in our world into our format.")
    p.add_argument("zarr", help="path of the .zarr store")
    p.add_argument("--out", required=True, help="dataset directory to create")
    p.add_argument("--render-size", type=int, default=64)
    p.add_argument("--val-episodes", type=int, default=10)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_import_zarr)

    p = subparsers.add_parser("data-stats", help="dataset statistics and a preview mosaic",
                              description="Counts, contact rate, 25-step goal difficulty, action spread.")
    p.add_argument("data", help="dataset directory")
    p.add_argument("--json", help="also write the statistics to this JSON file")
    p.add_argument("--preview", help="write a PNG mosaic of frames")
    p.set_defaults(func=_stats)
