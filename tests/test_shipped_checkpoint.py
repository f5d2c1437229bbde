"""The checkpoint we ship in checkpoints/pusht: complete, small, self-consistent, and it plans.

These tests read the committed files; they fail (not skip) if the checkpoint is missing, since
`wag-plan evaluate --seeds 0 1 2` is the first thing a user runs.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from wag_plan.cli import main

CHECKPOINT = Path(__file__).resolve().parent.parent / "checkpoints" / "pusht"
FILES = ("encoder.pt", "wag.pt", "mlp.pt", "proposal.pt", "episodes.npz", "provenance.json")


def test_checkpoint_is_complete_and_under_30_mb() -> None:
    for name in FILES:
        assert (CHECKPOINT / name).is_file(), f"{CHECKPOINT / name} missing: run `wag-plan reproduce`"
    total = sum(p.stat().st_size for p in CHECKPOINT.parent.rglob("*") if p.is_file())
    assert total < 30 * 2**20, f"checkpoints/ holds {total / 2**20:.1f} MB, the limit is 30 MB"
    assert (CHECKPOINT / "encoder.pt").stat().st_size < 10 * 2**20  # the encoder issue's weight limit


def test_weights_load_safely_and_belong_together() -> None:
    import torch

    from wag_plan.evaluation.world_model.latent_model import load_latent_model

    model = load_latent_model(CHECKPOINT, "wag", torch.device("cpu"))  # weights_only=True inside
    assert model.history_len == 3 and model.frameskip == 5 and model.action_dim == 10
    assert not model.observes_state, "the shipped encoder must read pixels, not the simulator state"
    baseline = load_latent_model(CHECKPOINT, "mlp", torch.device("cpu"))  # the two-stage baseline, same slots
    assert (baseline.frameskip, baseline.action_dim) == (5, 10)


def test_provenance_records_how_it_was_made() -> None:
    provenance = json.loads((CHECKPOINT / "provenance.json").read_text())
    for key in ("command", "config", "stages", "versions", "dataset", "encoder", "predictor", "evaluate"):
        assert key in provenance, key
    assert provenance["command"][:2] == ["wag-plan", "reproduce"]
    for stage in ("collect", "train-encoder", "encode", "train", "train-proposal", "evaluate",
                  "evaluate-cem-policy", "evaluate-policy", "evaluate-policy-closed-loop"):
        assert provenance["stages"][stage]["status"] == "finished" and provenance["stages"][stage]["wall_s"] > 0
    for run in ("evaluate", "evaluate_cem_policy", "evaluate_policy", "evaluate_policy_closed_loop"):
        assert 0.0 <= provenance[run]["mean_success_rate"] <= 1.0
    assert provenance["evaluate_policy_closed_loop"]["protocol"]["execute_blocks"] == 1
    # The published protocol is the headline: the default evaluate is CEM on seeds 0 1 2.
    assert provenance["evaluate"]["planner"] == "cem" and provenance["evaluate"]["planner_budget"] == "300/30/30"
    assert provenance["encoder"]["metrics"]["fg_ari"] > 0.5
    # mlp.pt: trained on the same data and slots, evaluated with the same published CEM on the same episodes.
    mlp = provenance["mlp_baseline"]
    assert mlp["training_log"]["predictor_config"]["predictor"] == "mlp"
    assert mlp["evaluate"]["model"] == "mlp" and mlp["evaluate"]["planner_budget"] == "300/30/30"
    assert mlp["evaluate"]["protocol"] == provenance["evaluate"]["protocol"]
    assert [s["seed"] for s in mlp["evaluate"]["seeds"]] == [s["seed"] for s in provenance["evaluate"]["seeds"]]


def test_a_small_evaluate_runs_on_it(tmp_path: Path) -> None:
    out = tmp_path / "res"
    assert main(["evaluate", "--seeds", "0", "--checkpoint", str(CHECKPOINT), "--episodes", "2", "--samples", "16",
                 "--elites", "4", "--iterations", "2", "--out", str(out), "--device", "cpu", "--no-progress"]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["seeds"][0]["episodes"] == 2 and len(results["records"]) == 2
    assert main(["evaluate", "--seeds", "0", "--checkpoint", str(CHECKPOINT), "--episodes", "2", "--planner", "policy",
                 "--execute-blocks", "1", "--out", str(tmp_path / "policy"), "--device", "cpu", "--no-progress"]) == 0
    closed = json.loads((tmp_path / "policy" / "results.json").read_text())
    assert closed["proposal_query"] == {"late_blocks": 1}  # the shipped policy is horizon conditioned
    with pytest.raises(SystemExit):
        main(["evaluate", "--checkpoint", str(CHECKPOINT), "--planner", "nonsense"])
