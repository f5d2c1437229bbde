"""`wag-plan lab plot-costs`: the planner's cost over its iterations, drawn from results.json files.

``evaluate`` with a sampling planner writes, per seed, ``cost_over_iterations``
(wag_plan.evaluation.cost_history.CostTrace: per plan index of the episode, the
mean over the batch's problems of each iteration's best and mean elite cost).
This command draws one line per results file and plan index (OpenCV), so one
sees whether the search was still improving when its iterations ran out.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from wag_plan.atomic_io import write_png_atomic

_COLOURS = [(200, 80, 30), (40, 150, 40), (30, 30, 200), (160, 40, 160), (20, 140, 180), (90, 90, 90)]


def plot_costs(results: list[Path], out: Path, size: tuple[int, int] = (720, 420)) -> int:
    """One line per results file and plan index: the seeds' mean best cost per iteration, divided by
    its iteration-0 value (so models with different cost scales share an axis). Returns lines drawn."""
    width, height = size
    left, right, top, bottom = 60, 20, 30, 40
    image = np.full((height, width, 3), 255, np.uint8)
    curves = []
    for path in results:
        summary = json.loads(Path(path).read_text())
        seeds = [s for s in summary.get("seeds", []) if s.get("cost_over_iterations")]
        if not seeds:
            raise ValueError(f"{path} has no cost_over_iterations (written by evaluate with a sampling planner)")
        for plan_index in sorted(seeds[0]["cost_over_iterations"]):
            rows = [np.asarray(s["cost_over_iterations"][plan_index]["best"]) for s in seeds
                    if plan_index in s["cost_over_iterations"]]
            curve = np.mean(np.stack(rows), axis=0)
            label = f"{summary.get('model')}/{summary.get('planner')} plan {plan_index}"
            curves.append((label, curve / max(abs(curve[0]), 1e-12)))
    y_max = max(1.0, max(float(c.max()) for _, c in curves))
    n_max = max(len(c) for _, c in curves)
    cv2.rectangle(image, (left, top), (width - right, height - bottom), (0, 0, 0), 1)

    def point(i: int, y: float) -> tuple[int, int]:
        x = left + (width - left - right) * i / max(n_max - 1, 1)
        return int(round(x)), int(round(height - bottom - (height - top - bottom) * y / y_max))

    for k, (label, curve) in enumerate(curves):
        colour = _COLOURS[k % len(_COLOURS)]
        pts = np.array([point(i, float(y)) for i, y in enumerate(curve)], np.int32)
        cv2.polylines(image, [pts], False, colour, 2)
        cv2.putText(image, label, (width - right - 230, top + 18 + 18 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1)
    cv2.putText(image, f"best cost / iteration-0 best (y up to {y_max:.2f}); x: iteration 0..{n_max - 1}",
                (left, height - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    write_png_atomic(out, image)
    return len(curves)


def _run(args: argparse.Namespace) -> int:
    n = plot_costs(args.results, args.out)
    print(f"summary: {n} cost curves from {len(args.results)} results file(s) -> {args.out}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("plot-costs", help="plot the planner's cost over iterations from results.json files",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("results", type=Path, nargs="+", help="results.json files of `wag-plan evaluate`")
    p.add_argument("--out", type=Path, required=True, help="PNG to write")
    p.set_defaults(func=_run)
