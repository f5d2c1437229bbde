"""Crash-safe result files and resuming per finished seed.

``OUT/seeds/seed_<k>.json`` is written atomically as soon as seed k finishes;
``OUT/results.json`` is written atomically at the end. A rerun with the same
configuration (same fingerprint: model, planner, budgets, protocol, cost and the
content hashes of the checkpoint files) reuses the finished seeds; a directory
holding results of another configuration is refused rather than mixed.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

from wag_plan.atomic_io import write_json_atomic

RESULTS_FILE = "results.json"


def file_digest(path: str | os.PathLike) -> str:
    """sha256 (first 16 hex digits) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def fingerprint_of(config: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:16]


class ResultStore:
    """Per-seed partial results and the final results file under ``out_dir``."""

    def __init__(self, out_dir: str | os.PathLike, config: dict[str, Any], resume: bool = True) -> None:
        self.out_dir = Path(out_dir)
        self.config = config
        self.fingerprint = fingerprint_of(config)
        self.resume = resume

    def seed_path(self, seed: int) -> Path:
        return self.out_dir / "seeds" / f"seed_{int(seed)}.json"

    def load_seed(self, seed: int) -> dict[str, Any] | None:
        """The finished result of ``seed`` from an earlier run of the same configuration, if any."""
        path = self.seed_path(seed)
        if not self.resume or not path.is_file():
            return None
        try:
            saved = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise ValueError(f"unreadable partial result {path}: {err}; delete it or pass --no-resume") from err
        if not isinstance(saved, dict) or not isinstance(saved.get("result"), dict):
            raise ValueError(f"{path} is not a seed result of wag-plan evaluate (no \"result\" entry); delete it "
                             "or pass --no-resume")
        if saved.get("fingerprint") != self.fingerprint:
            old = saved.get("config", {})
            diff = sorted(k for k in set(old) | set(self.config) if old.get(k) != self.config.get(k))
            raise ValueError(f"{self.out_dir} holds results of another configuration (differs in {diff}); "
                             "use another --out or pass --no-resume to overwrite")
        return saved["result"]

    def save_seed(self, seed: int, result: dict[str, Any]) -> None:
        write_json_atomic(self.seed_path(seed), {"fingerprint": self.fingerprint, "config": self.config,
                                                 "result": result})

    def save_results(self, summary: dict[str, Any]) -> Path:
        path = self.out_dir / RESULTS_FILE
        write_json_atomic(path, {**summary, "fingerprint": self.fingerprint})
        return path
