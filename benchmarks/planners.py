"""Accuracy and overhead of the planners in ``planners/``.

    python benchmarks/planners.py [--json FILE] [--repeats 7]

1. Accuracy: CEM (and, for reference, iCEM / MPPI / random shooting) on a
   quadratic with a known optimum and on Rosenbrock costs; prints the max
   absolute error of the returned actions against the optimum.
2. Overhead: the planner's own time (sampling, selection, refitting) for
   50 problems x 300 samples x 30 iterations x horizon 5 x action_dim 10 with
   a near-free cost, next to a naive per-problem Python-loop CEM measured in the
   same run. The machine is shared and noisy: runs are interleaved, and both
   wall time and process CPU time (the planner's own compute with one thread,
   immune to waiting for a busy core) are reported; the limit is checked on
   the minimum CPU time.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

# This file is itself named planners.py: drop its folder from the import path,
# or `import planners` would import this script instead of the package.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
sys.path.insert(0, str(_HERE.parent))

import torch  # noqa: E402

import planners  # noqa: E402
from planners.random_streams import PlannerRandomness  # noqa: E402

OVERHEAD_LIMIT_S = 0.2
SHAPE = dict(n_problems=50, horizon=5, action_dim=10)


# --------------------------------------------------------------------------- costs
def quadratic_cost(target: torch.Tensor) -> planners.CostFn:
    """Sum of squares to ``target (P, H, A)``; optimum = target, cost 0."""
    return lambda actions: ((actions - target.unsqueeze(1)) ** 2).sum(dim=(-2, -1))


def rosenbrock_cost(actions: torch.Tensor) -> torch.Tensor:
    """One 2-D Rosenbrock per time step, on action dims (0, 1); optimum = all ones."""
    x, y = actions[..., 0], actions[..., 1]
    return ((1 - x) ** 2 + 100.0 * (y - x**2) ** 2).sum(dim=-1)


def near_free_cost(actions: torch.Tensor) -> torch.Tensor:
    """(P, N): one element per sample, so timing measures the planner, not the cost."""
    return actions[..., 0, 0]


# ----------------------------------------------------------------------- baseline
def naive_loop_cem(cost_fn: planners.CostFn, init_mean: torch.Tensor, *, num_samples: int = 300,
                   num_elites: int = 30, iterations: int = 30, seed: int = 0) -> torch.Tensor:
    """Reference-style CEM: Python loops over iterations *and problems*, one cost call per problem."""
    generator = torch.Generator().manual_seed(seed)
    mean = init_mean.clone()
    std = torch.ones_like(init_mean)
    n_problems, horizon, action_dim = init_mean.shape
    for _ in range(iterations):
        for p in range(n_problems):
            samples = torch.randn(num_samples, horizon, action_dim, generator=generator) * std[p] + mean[p]
            samples[0] = mean[p]
            costs = cost_fn(samples.unsqueeze(0))[0]
            elites = samples[torch.argsort(costs)[:num_elites]]
            mean[p] = elites.mean(dim=0)
            std[p] = elites.std(dim=0)
    return mean


# -------------------------------------------------------------------------- helpers
def max_error(actions: torch.Tensor, optimum: torch.Tensor) -> float:
    return float((actions - optimum).abs().max())


def accuracy_rows() -> list[dict]:
    gen = torch.Generator().manual_seed(123)
    p, h, a = SHAPE["n_problems"], SHAPE["horizon"], SHAPE["action_dim"]
    target = 0.5 * torch.randn(p, h, a, generator=gen)
    small_target = torch.tensor([[0.5, -1.0], [-0.5, 1.0], [0.8, 0.2]]).view(1, 3, 2) * torch.tensor(
        [1.0, -0.5, 0.7]).view(3, 1, 1)
    ones2 = torch.ones(10, 1, 2, dtype=torch.float64)
    ones10 = torch.ones(10, 5, 2, dtype=torch.float64)
    mppi = dict(num_samples=200, temperature=0.1, momentum=0.5, adapt_std=True)
    # (cost name, planner name, planner, cost, optimum, tolerance on the max abs error or None = info)
    cases = [
        ("quadratic 3 x H3 x A2", "CEM defaults", planners.CEM(), quadratic_cost(small_target), small_target, 1e-4),
        ("quadratic 3 x H3 x A2", "ICEM(iterations=20, decay=1)", planners.ICEM(iterations=20, population_decay=1.0),
         quadratic_cost(small_target), small_target, None),
        ("quadratic 3 x H3 x A2", "MPPI(200, T=0.1, mom 0.5, adapt_std)", planners.MPPI(**mppi),
         quadratic_cost(small_target), small_target, None),
        ("quadratic 50 x H5 x A10", "CEM defaults", planners.CEM(), quadratic_cost(target), target, 0.1),
        ("quadratic 50 x H5 x A10", "CEM(1000 samples, 100 elites)", planners.CEM(num_samples=1000, num_elites=100),
         quadratic_cost(target), target, None),
        ("rosenbrock 2-D (H1 x A2)", "CEM defaults", planners.CEM(), rosenbrock_cost, ones2, None),
        ("rosenbrock 2-D (H1 x A2)", "CEM(min_std=0.01, iterations=300)", planners.CEM(min_std=0.01, iterations=300),
         rosenbrock_cost, ones2, 0.05),
        ("rosenbrock 10-D (H5 x A2)", "CEM(min_std=0.01, iterations=300)", planners.CEM(min_std=0.01, iterations=300),
         rosenbrock_cost, ones10, None),
    ]
    rows = []
    for cost_name, planner_name, planner, cost_fn, optimum, tolerance in cases:
        plan = planner.optimize(cost_fn, torch.zeros_like(optimum))
        error = (plan.actions - optimum).abs()
        rows.append(dict(
            cost=cost_name, planner=planner_name, max_abs_error=float(error.max()),
            rms_error=float(error.pow(2).mean().sqrt()), median_final_cost=float(plan.costs.median()),
            tolerance=tolerance, passed=None if tolerance is None else float(error.max()) <= tolerance,
        ))
    return rows


def noise_floor(init: torch.Tensor) -> None:
    """Only the N(0, 1) draws CEM needs (30 x per-problem streams): the sampling floor."""
    streams = PlannerRandomness(0).streams(range(init.shape[0]), init.device)
    for _ in range(30):
        streams.standard_normal((300, *init.shape[1:]), init.dtype)


def time_call(fn: Callable[[], object]) -> tuple[float, float]:
    """(wall seconds, process CPU seconds) of one call.

    With one torch thread the CPU time is the planner's own compute: unlike the
    wall time it does not count the time spent waiting for a core that other
    jobs on this shared machine hold.
    """
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - wall, time.process_time() - cpu


def overhead_rows(repeats: int) -> list[dict]:
    init = torch.zeros(SHAPE["n_problems"], SHAPE["horizon"], SHAPE["action_dim"])
    contenders: dict[str, Callable[[], object]] = {
        "CEM defaults (batched)": lambda: planners.CEM(seed=0).optimize(near_free_cost, init),
        "naive per-problem loop CEM (baseline)": lambda: naive_loop_cem(near_free_cost, init),
        "  of which: N(0,1) noise alone (floor)": lambda: noise_floor(init),
        "ICEM defaults (10 it, decaying population)": lambda: planners.ICEM().optimize(near_free_cost, init),
        "ICEM 30 it, 300 samples, no decay": lambda: planners.ICEM(iterations=30, population_decay=1.0)
        .optimize(near_free_cost, init),
        "MPPI defaults": lambda: planners.MPPI().optimize(near_free_cost, init),
        "CEM truncated-normal bounds [-1, 1]": lambda: planners.CEM(bounds=planners.ActionBounds(-1.0, 1.0, "truncate"))
        .optimize(near_free_cost, init),
        "RandomShooting(9000)": lambda: planners.RandomShooting(num_samples=9000).optimize(near_free_cost, init),
    }
    walls: dict[str, list[float]] = {name: [] for name in contenders}
    cpus: dict[str, list[float]] = {name: [] for name in contenders}
    for fn in contenders.values():
        fn()  # warm-up: allocator, lazy init
    for _ in range(repeats):
        # Interleaved so that every contender sees the same load on the shared machine.
        for name, fn in contenders.items():
            wall, cpu = time_call(fn)
            walls[name].append(wall)
            cpus[name].append(cpu)
    return [
        dict(name=name, wall_min_s=min(walls[name]), wall_median_s=statistics.median(walls[name]),
             cpu_min_s=min(cpus[name]), cpu_median_s=statistics.median(cpus[name]), runs=repeats)
        for name in contenders
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, help="write the results to this JSON file")
    parser.add_argument("--repeats", type=int, default=7, help="timed runs per contender (default 7)")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    accuracy = accuracy_rows()
    print("\nAccuracy: |actions - optimum| over all problems and entries; tolerance on the max")
    print(f"{'cost':<26} {'planner':<38} {'max err':>9} {'rms err':>9} {'tol':>7}  result")
    for row in accuracy:
        tol = "-" if row["tolerance"] is None else f"{row['tolerance']:g}"
        verdict = "info" if row["passed"] is None else ("PASS" if row["passed"] else "FAIL")
        print(f"{row['cost']:<26} {row['planner']:<38} {row['max_abs_error']:>9.1e} {row['rms_error']:>9.1e} "
              f"{tol:>7}  {verdict}")

    overhead = overhead_rows(args.repeats)
    print(f"\nOverhead, 50 problems x 300 samples x 30 iterations x H 5 x A 10, near-free cost, "
          f"{args.threads} thread(s), {args.repeats} interleaved runs")
    print(f"{'planner':<46} {'cpu min':>8} {'cpu med':>8} {'wall min':>9} {'wall med':>9}   [s]")
    for row in overhead:
        print(f"{row['name']:<46} {row['cpu_min_s']:>8.3f} {row['cpu_median_s']:>8.3f} "
              f"{row['wall_min_s']:>9.3f} {row['wall_median_s']:>9.3f}")
    cem_row, naive_row = overhead[0], overhead[1]
    speedup = naive_row["cpu_median_s"] / cem_row["cpu_median_s"]
    overhead_ok = cem_row["cpu_min_s"] <= OVERHEAD_LIMIT_S
    print(f"\nCEM overhead {cem_row['cpu_min_s']:.3f} s CPU (min; median {cem_row['cpu_median_s']:.3f} s, "
          f"wall min {cem_row['wall_min_s']:.3f} s) vs limit {OVERHEAD_LIMIT_S} s: "
          f"{'PASS' if overhead_ok else 'FAIL'}; naive loop / CEM = {speedup:.2f} (median CPU time)")

    accuracy_ok = all(row["passed"] is not False for row in accuracy)
    result = dict(
        machine=dict(platform=platform.platform(), python=platform.python_version(), torch=torch.__version__,
                     threads=args.threads),
        accuracy=accuracy,
        overhead=overhead,
        overhead_limit_s=OVERHEAD_LIMIT_S,
        overhead_criterion="CEM cpu_min_s <= overhead_limit_s (1 torch thread)",
        naive_over_cem_cpu_median=speedup,
        passed=bool(accuracy_ok and overhead_ok),
    )
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0 if result["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
