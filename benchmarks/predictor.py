"""WaG vs C-JEPA: training speed and peak training memory, and WaG's planning rollout latency.

    python benchmarks/predictor.py --json results/predictor_bench.json [--batches 10]

"Epoch" here = ``--batches`` training steps on batches of 256 synthetic windows
(T_h + T_p = 6 frames of 4 x 128 slots, proprio, action blocks), the same data
and batch for every model; the JSON also extrapolates to a full epoch of a
~200k-row dataset. Each model trains in a fresh subprocess; peak memory is, on
CPU, the growth of the peak RSS over the process's own baseline (taken after
building the model, the optimizer and the data), on GPU
``torch.cuda.max_memory_allocated``. ``rollout_ms`` is the median latency of one
planning call: 300 candidates x 5 steps from a shared history of 3 frames, only
the last frame read out (``final_only``, as the planner's last-step cost asks;
``_all_steps``: every frame read out, the baseline), under
``torch.inference_mode`` (``rollout_cpu_ms``: the CPU time it used, all threads,
which a busy shared machine inflates less than the wall time). The
``_bf16`` figures run the same call with bfloat16 weights and inputs
(what ``wag-plan evaluate --precision bfloat16`` ran until git f9f5d1d); ``--rollout-only`` measures just the
rollouts, float32 and bfloat16 interleaved. The load average is recorded beside
the numbers.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode

from wag_plan.model import CJepaConfig, WagConfig, WindowBatch, build_predictor
from wag_plan.model.config import PAPER_MLP_WIDTH
from wag_plan.training.config import TrainConfig
from wag_plan.training.loop import optimizer_param_groups

BATCH = 256
DATASET_WINDOWS = 200_000 - 25 * 700  # ~200k rows in ~700 episodes; a 6-frame window spans 26 rows
MODELS = {
    "wag": WagConfig(),
    f"wag_w{PAPER_MLP_WIDTH}": WagConfig(mlp_width=PAPER_MLP_WIDTH),
    "wag_edge": WagConfig(messages="edge"),
    "cjepa": CJepaConfig(),
}


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux reports KiB


def _synthetic_batches(n: int, device: torch.device) -> list[WindowBatch]:
    g = torch.Generator().manual_seed(0)
    return [WindowBatch(torch.randn(BATCH, 6, 4, 128, generator=g), torch.randn(BATCH, 6, 4, generator=g),
                        torch.randn(BATCH, 5, 10, generator=g)).to(device) for _ in range(n)]


def train_worker(name: str, batches: int, device: torch.device) -> dict[str, Any]:
    """Time ``batches`` training steps of one model; measure its peak training memory."""
    torch.manual_seed(0)
    model = build_predictor(MODELS[name]).to(device).train()
    optimizer = torch.optim.AdamW(optimizer_param_groups(model, TrainConfig()))
    data = _synthetic_batches(4, device)
    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated() / 2**20
    else:
        base = _peak_rss_mib()

    def step(window: WindowBatch) -> None:
        parts = model(window)
        optimizer.zero_grad(set_to_none=True)
        parts.total.backward()
        optimizer.step()

    step(data[0])  # warm-up (allocator, optimizer state)
    if device.type == "cuda":
        torch.cuda.synchronize()
    start, cpu_start = time.perf_counter(), time.process_time()
    for i in range(batches):
        step(data[i % len(data)])
    if device.type == "cuda":
        torch.cuda.synchronize()
    seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu_start
    peak = (torch.cuda.max_memory_allocated() / 2**20 if device.type == "cuda" else _peak_rss_mib()) - base
    return {"epoch_s": seconds, "epoch_cpu_s": cpu_seconds, "peak_mib": peak, "step_ms": 1000 * seconds / batches,
            "parameters": sum(p.numel() for p in model.parameters())}


def rollout_ms(config: WagConfig | CJepaConfig, device: torch.device, repeats: int, candidates: int = 300,
               horizon: int = 5, shared_history: bool = True, dtype: torch.dtype = torch.float32,
               final_only: bool = True) -> float:
    """Median wall-clock latency of one planning rollout call (ms)."""
    return rollout_timing(config, device, repeats, candidates, horizon, shared_history, dtype, final_only)[0]


def rollout_timing(config: WagConfig | CJepaConfig, device: torch.device, repeats: int, candidates: int = 300,
                   horizon: int = 5, shared_history: bool = True,
                   dtype: torch.dtype = torch.float32, final_only: bool = True) -> tuple[float, float]:
    """Median wall-clock and CPU (all threads) time of one planning rollout call, in ms
    (``dtype``: the predictor's weights and inputs, as ``wag-plan evaluate --precision``;
    ``final_only``: read out the last frame only, as the planner does with its last-step cost)."""
    torch.manual_seed(0)
    model = build_predictor(config).to(device, dtype).eval()
    b = 1 if shared_history else candidates
    history = (torch.randn(b, 3, 4, 128, device=device, dtype=dtype), torch.randn(b, 3, 4, device=device, dtype=dtype),
               torch.randn(b, 2, 10, device=device, dtype=dtype))
    actions = torch.randn(candidates, horizon, 10, device=device, dtype=dtype)
    wall, cpu = [], []
    with torch.inference_mode():
        for i in range(repeats + 3):
            if device.type == "cuda":
                torch.cuda.synchronize()
            start, cpu_start = time.perf_counter(), time.process_time()
            model.rollout(*history, actions, final_only=final_only)
            if device.type == "cuda":
                torch.cuda.synchronize()
            if i >= 3:  # the first calls warm up
                wall.append(time.perf_counter() - start)
                cpu.append(time.process_time() - cpu_start)
    return 1000 * statistics.median(wall), 1000 * statistics.median(cpu)


def gflop(config: WagConfig | CJepaConfig, candidates: int = 300, horizon: int = 5) -> tuple[float, float]:
    """Counted GFLOP of one planning rollout call and of one training step (forward + backward) on 256."""
    torch.manual_seed(0)
    model = build_predictor(config)
    history = (torch.randn(1, 3, 4, 128), torch.randn(1, 3, 4), torch.randn(1, 2, 10))
    # Train mode under no_grad: the same arithmetic as eval, but no fused Transformer fast path,
    # whose kernels the counter cannot see (dropout adds no matmuls).
    with torch.no_grad(), FlopCounterMode(display=False) as rollout_count:
        model.train().rollout(*history, torch.randn(candidates, horizon, 10))
    with FlopCounterMode(display=False) as train_count:
        model.train()(_synthetic_batches(1, torch.device("cpu"))[0]).total.backward()
    return rollout_count.get_total_flops() / 1e9, train_count.get_total_flops() / 1e9


def _run_worker(name: str, batches: int, device: str, threads: int) -> dict[str, Any]:
    cmd = [sys.executable, __file__, "--worker", name, "--batches", str(batches), "--device", device,
           "--threads", str(threads)]
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"benchmark worker {name} failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", type=Path, help="write the results here")
    parser.add_argument("--batches", type=int, default=10, help="training steps of 256 per 'epoch'")
    parser.add_argument("--repeats", type=int, default=30, help="rollout calls to take the median of")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--threads", type=int, default=torch.get_num_threads(), help="torch CPU threads")
    parser.add_argument("--rollout-only", action="store_true",
                        help="only the rollout latencies, float32 vs bfloat16 interleaved (no training)")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if args.worker:
        print(json.dumps(train_worker(args.worker, args.batches, device)))
        return 0

    if args.rollout_only:
        # Both precisions interleaved in one run, so that machine load affects them alike.
        shipped = WagConfig(pred_len=5, action_edges="all")
        runs = (("rollout_ms", WagConfig(), torch.float32, True), ("rollout_ms_bf16", WagConfig(), torch.bfloat16, True),
                ("rollout_ms_shipped", shipped, torch.float32, True),
                # The same with per-edge messages (--messages edge), against the line above.
                ("rollout_ms_shipped_edge", dataclasses.replace(shipped, messages="edge"), torch.float32, True),
                ("rollout_ms_shipped_bf16", shipped, torch.bfloat16, True),
                # Every frame read out (what a caller of rollout() gets by default), the baseline.
                ("rollout_ms_all_steps", WagConfig(), torch.float32, False),
                ("rollout_ms_shipped_all_steps", shipped, torch.float32, False))
        pairs: dict[str, list[float]] = {key: [] for key, *_ in runs}
        for _ in range(3):
            for key, cfg, dt, final_only in runs:
                pairs[key].append(rollout_ms(cfg, device, args.repeats, dtype=dt, final_only=final_only))
        result = {"device": args.device, "torch_threads": torch.get_num_threads(),
                  "load_average_1min": os.getloadavg()[0],
                  **{key: statistics.median(values) for key, values in pairs.items()}}
        _emit(result, args.json)
        return 0

    trained = {name: _run_worker(name, args.batches, args.device, args.threads) for name in MODELS}
    wag, cjepa = trained["wag"], trained["cjepa"]
    wide = trained[f"wag_w{PAPER_MLP_WIDTH}"]
    full_epoch_batches = DATASET_WINDOWS // BATCH
    rollout_wall, rollout_cpu = rollout_timing(WagConfig(), device, args.repeats)
    result = {
        "device": args.device,
        "torch_threads": torch.get_num_threads(),
        "load_average_1min": os.getloadavg()[0],
        "epoch_definition": f"{args.batches} training steps on batches of {BATCH} synthetic windows",
        "wag_epoch_s": wag["epoch_s"],
        "cjepa_epoch_s": cjepa["epoch_s"],
        "wag_peak_mib": wag["peak_mib"],
        "cjepa_peak_mib": cjepa["peak_mib"],
        "rollout_ms": rollout_wall,
        "rollout_cpu_ms": rollout_cpu,
        "rollout_ms_all_steps": rollout_ms(WagConfig(), device, args.repeats, final_only=False),
        "speedup": cjepa["epoch_s"] / wag["epoch_s"],
        "memory_ratio": cjepa["peak_mib"] / max(wag["peak_mib"], 1e-9),
        "wag_mlp_width": WagConfig().mlp_width,
        f"wag_w{PAPER_MLP_WIDTH}_epoch_s": wide["epoch_s"],
        f"wag_w{PAPER_MLP_WIDTH}_peak_mib": wide["peak_mib"],
        f"rollout_ms_w{PAPER_MLP_WIDTH}": rollout_ms(WagConfig(mlp_width=PAPER_MLP_WIDTH), device, args.repeats),
        "rollout_ms_slide": rollout_ms(WagConfig(beyond_horizon="slide"), device, args.repeats),
        # The shipped checkpoint's settings (wag-plan reproduce): T_p 5, action edges to all nodes.
        "rollout_ms_shipped": rollout_ms(WagConfig(pred_len=5, action_edges="all"), device, args.repeats),
        "rollout_ms_shipped_edge": rollout_ms(WagConfig(pred_len=5, action_edges="all", messages="edge"), device,
                                              args.repeats),
        "rollout_ms_bf16": rollout_ms(WagConfig(), device, args.repeats, dtype=torch.bfloat16),
        "rollout_ms_shipped_bf16": rollout_ms(WagConfig(pred_len=5, action_edges="all"), device, args.repeats,
                                              dtype=torch.bfloat16),
        "rollout_ms_unshared_history": rollout_ms(WagConfig(), device, args.repeats, shared_history=False),
        "cjepa_rollout_ms": rollout_ms(CJepaConfig(), device, max(3, args.repeats // 10)),
        "gflop_rollout_and_train_step": {name: gflop(cfg) for name, cfg in MODELS.items()},
        "step_ms": {name: r["step_ms"] for name, r in trained.items()},
        "epoch_cpu_s": {name: r["epoch_cpu_s"] for name, r in trained.items()},
        "parameters": {name: r["parameters"] for name, r in trained.items()},
        "wag_est_full_epoch_s": wag["step_ms"] / 1000 * full_epoch_batches,
        "wag_est_30_epochs_min": wag["step_ms"] / 1000 * full_epoch_batches * 30 / 60,
        "full_epoch_batches": full_epoch_batches,
    }
    _emit(result, args.json)
    return 0


def _emit(result: dict[str, Any], path: Path | None) -> None:
    text = json.dumps(result, indent=2)
    print(text)
    if path:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n")


if __name__ == "__main__":
    sys.exit(main())
