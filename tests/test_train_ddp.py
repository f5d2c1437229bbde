"""Data-parallel training: 2 CPU processes (torchrun, gloo) give the loss curve of 1 process
with the same global batch. Runs in the default test suite (about 15 s)."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from test_train_data import make_fake_dataset
from wag_plan.cli import main

FLAGS = ["--epochs", "2", "--batch-size", "32", "--mlp-width", "32", "--no-progress", "--device", "cpu"]


def _curve(run: Path) -> list[list[float]]:
    rows = list(csv.DictReader((run / "log.csv").open()))
    return [[float(r[k]) for k in ("train_loss", "val_loss", "val_mask", "val_futu")] for r in rows]


def test_two_processes_match_one(tmp_path: Path) -> None:
    data = make_fake_dataset(tmp_path / "data", train_episodes=4, val_episodes=1)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    launched = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
         "-m", "wag_plan.cli", "train", "--data", str(data), "--out", str(tmp_path / "ddp"), *FLAGS],
        env=env, capture_output=True, text=True, timeout=120)
    assert launched.returncode == 0, launched.stderr[-3000:]
    assert launched.stdout.count("wag-plan train:") == 1  # one summary, from rank 0

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        assert main(["train", "--data", str(data), "--out", str(tmp_path / "single"), *FLAGS]) == 0
    finally:
        torch.set_num_threads(before)
    single, ddp = _curve(tmp_path / "single"), _curve(tmp_path / "ddp")
    assert len(single) == len(ddp) == 2
    for a, b in zip(single, ddp):
        assert b == pytest.approx(a, rel=1e-4, abs=1e-6)


def test_devices_resolve_in_one_place_with_clear_errors():
    import torch

    from wag_plan.device import resolve_device

    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match="unknown device"):
        resolve_device("gpu0")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            resolve_device("cuda")


def test_thread_counts_are_applied_and_checked():
    import torch

    from wag_plan.device import apply_threads

    before = torch.get_num_threads()
    try:
        apply_threads(None)
        assert torch.get_num_threads() == before
        apply_threads(1)
        assert torch.get_num_threads() == 1
        with pytest.raises(ValueError, match="--threads"):
            apply_threads(0)
    finally:
        torch.set_num_threads(before)
