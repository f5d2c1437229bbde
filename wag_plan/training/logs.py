"""Per-epoch training logs: ``log.csv`` and ``log.json`` in the run directory, rewritten atomically."""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

from wag_plan.atomic_io import write_bytes_atomic, write_json_atomic

CSV_COLUMNS: tuple[str, ...] = ("epoch", "train_loss", "train_mask", "train_futu", "val_loss", "val_mask",
                                "val_futu", "val_rollout", "seconds", "batches", "partial", "best")
OPTIONAL_CSV_COLUMNS: tuple[str, ...] = ("val_extra_rollout",)


def write_logs(run_dir: Path, history: list[dict[str, Any]], header: dict[str, Any]) -> None:
    """history: one dict per epoch with the CSV columns; header: configs and data info for the JSON."""
    buffer = io.StringIO()
    # Optional columns (val_extra_rollout with --extra-data) follow the fixed ones when present.
    optional = [key for key in OPTIONAL_CSV_COLUMNS if history and key in history[0]]
    writer = csv.DictWriter(buffer, fieldnames=[*CSV_COLUMNS, *optional], extrasaction="ignore",
                            lineterminator="\n")
    writer.writeheader()
    writer.writerows(history)
    write_bytes_atomic(run_dir / "log.csv", buffer.getvalue().encode("utf-8"))
    write_json_atomic(run_dir / "log.json", {**header, "epochs": history})
