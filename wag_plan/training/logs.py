"""Per-epoch training logs: ``log.csv`` and ``log.json`` in the run directory, rewritten atomically."""

from __future__ import annotations

import csv
import io
import os
import tempfile
from pathlib import Path
from typing import Any

from wag_plan.atomic_io import write_json_atomic

CSV_COLUMNS: tuple[str, ...] = ("epoch", "train_loss", "train_mask", "train_futu", "val_loss", "val_mask",
                                "val_futu", "val_rollout", "seconds", "batches", "partial", "best")


def _write_text_atomic(path: Path, text: str) -> None:
    # wag_plan.atomic_io has no plain-text writer; same temp-then-rename pattern.
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", newline="") as f:
            f.write(text)
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)


def write_logs(run_dir: Path, history: list[dict[str, Any]], header: dict[str, Any]) -> None:
    """history: one dict per epoch with the CSV columns; header: configs and data info for the JSON."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=CSV_COLUMNS, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows(history)
    _write_text_atomic(run_dir / "log.csv", buffer.getvalue())
    write_json_atomic(run_dir / "log.json", {**header, "epochs": history})
