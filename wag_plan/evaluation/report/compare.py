"""Paired comparison of two evaluations on the same episodes: ``wag-plan compare A B``.

Two planners run on the same start/goal pairs succeed on mostly the same
episodes, so the difference of their success counts is judged by the episodes
where they disagree, not by the spread over seeds: of the ``n`` discordant
episodes, A alone solved ``a`` and B alone ``b``; under "equally good" each
discordant episode is A's with probability 1/2, and the exact two-sided sign
test (McNemar's exact test) gives the p-value of a split at least as uneven.

``--also A2 B2`` (repeatable) pools more pairs of evaluations into the same test, e.g. the
held-out seeds beside seeds 0 1 2: ``wag-plan compare A B --also A345 B345``. Each side's
files must hold distinct episodes, and both sides the same ones.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from wag_plan.evaluation.report.summary import DIFFICULTY_BINS, block_goal_distance, difficulty_bin

# Fields that identify an episode: the same seed, index and rows, and the same start state (two
# bundles of the same shape draw the same rows, from other trajectories).
_EPISODE_KEY = ("seed", "index", "start_row", "goal_row")


@dataclass(frozen=True)
class PairedComparison:
    episodes: int
    successes_a: int
    successes_b: int
    only_a: int     # episodes A solved and B did not
    only_b: int
    p_value: float  # exact two-sided sign test on only_a vs only_b
    # DIFFICULTY_BINS name -> (episodes, successes_a, successes_b); empty when the records hold no goal poses.
    by_difficulty: dict[str, tuple[int, int, int]]


def sign_test_p_value(only_a: int, only_b: int) -> float:
    """Exact two-sided p-value of ``only_a`` against ``only_b`` discordant pairs (1.0 when there are none)."""
    n = only_a + only_b
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(only_a, only_b) + 1)) / 2.0 ** n
    return min(1.0, 2.0 * tail)


def _records(path: Path) -> dict[tuple[Any, ...], dict[str, Any]]:
    file = path / "results.json" if path.is_dir() else path
    if not file.is_file():
        raise FileNotFoundError(f"{file} not found: give a results.json of `wag-plan evaluate` or its --out folder")
    results = json.loads(file.read_text())
    records = results.get("records")
    if results.get("kind") != "wag_plan_evaluation" or not isinstance(records, list):
        raise ValueError(f"{file} is not a `wag-plan evaluate` results file with per-episode records")
    return {(*(r[k] for k in _EPISODE_KEY), *r["start_state"]): r for r in records}


def _pooled_records(paths: Sequence[Path]) -> dict[tuple[Any, ...], dict[str, Any]]:
    """The records of several results files, refused if one episode is in two of them."""
    pooled: dict[tuple[Any, ...], dict[str, Any]] = {}
    for path in paths:
        records = _records(path)
        repeated = set(records) & set(pooled)
        if repeated:
            raise ValueError(f"{path} holds {len(repeated)} episodes already pooled from "
                             f"{[str(p) for p in paths]}: pool evaluations of different seeds or episodes")
        pooled.update(records)
    return pooled


def compare(a: str | os.PathLike | Sequence[str | os.PathLike],
            b: str | os.PathLike | Sequence[str | os.PathLike]) -> PairedComparison:
    """Pair the episodes of results ``a`` and ``b`` (each one results file or several, pooled); refuse
    unless both sides hold the same episodes."""
    # One path (str or Path) or several: a str must not be taken for a sequence of characters.
    paths_a, paths_b = [[Path(x)] if isinstance(x, (str, os.PathLike)) else [Path(p) for p in x] for x in (a, b)]
    records_a, records_b = _pooled_records(paths_a), _pooled_records(paths_b)
    if set(records_a) != set(records_b):
        names_a, names_b = " + ".join(map(str, paths_a)), " + ".join(map(str, paths_b))
        raise ValueError(f"{names_a} and {names_b} hold different episodes ({len(set(records_a) ^ set(records_b))} "
                         "not in both): a paired comparison needs the same seeds, --episodes and episodes file")
    ra = {k: bool(r["success"]) for k, r in records_a.items()}
    rb = {k: bool(records_b[k]["success"]) for k in ra}
    only_a = sum(ra[k] and not rb[k] for k in ra)
    only_b = sum(rb[k] and not ra[k] for k in ra)
    split: dict[str, tuple[int, int, int]] = {}
    if all("goal_state" in r for r in records_a.values()):
        bins = {k: difficulty_bin(block_goal_distance(r)) for k, r in records_a.items()}
        split = {name: (sum(bins[k] == name for k in ra), sum(ra[k] for k in ra if bins[k] == name),
                        sum(rb[k] for k in ra if bins[k] == name)) for name in DIFFICULTY_BINS}
    return PairedComparison(len(ra), sum(ra.values()), sum(rb.values()), only_a, only_b,
                            sign_test_p_value(only_a, only_b), split)


def _run(args: argparse.Namespace) -> int:
    paths_a, paths_b = [args.a, *(a for a, _ in args.also)], [args.b, *(b for _, b in args.also)]
    c = compare(paths_a, paths_b)
    print(f"A {' + '.join(map(str, paths_a))}: {c.successes_a} of {c.episodes} solved\n"
          f"B {' + '.join(map(str, paths_b))}: {c.successes_b} of {c.episodes} solved")
    if c.by_difficulty:
        print("by goal difficulty (A / B of n): " + ", ".join(
            f"{name} {sa} / {sb} of {n}" for name, (n, sa, sb) in c.by_difficulty.items()))
    print(f"summary: A alone solved {c.only_a}, B alone {c.only_b} of {c.episodes} paired episodes; exact sign "
          f"test p = {c.p_value:.3f} (two-sided)")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("compare", help="paired comparison of two evaluations on the same episodes",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("a", type=Path, help="results.json (or the --out folder) of one `wag-plan evaluate`")
    p.add_argument("b", type=Path, help="the other, on the same seeds and episodes")
    p.add_argument("--also", nargs=2, type=Path, action="append", default=[], metavar=("A2", "B2"),
                   help="another pair of evaluations (other seeds) pooled into the same test; repeatable")
    p.set_defaults(func=_run)
