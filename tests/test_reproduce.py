"""`wag-plan reproduce` end to end on a tiny budget: every stage runs, resume skips finished ones."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import torch

TINY = ["--episodes", "3", "--val-episodes", "2", "--episode-steps", "60", "--encoder-kind", "state",
        "--derived-episodes", "4", "--derived-val-episodes", "2",
        "--predictor-epochs", "1", "--predictor-batch-size", "16", "--proposal-epochs", "1",
        "--proposal-width", "32", "--proposal-hidden-layers", "1", "--eval-seeds", "0", "--eval-episodes", "2",
        "--eval-samples", "20", "--eval-iterations", "2", "--device", "cpu", "--workers", "1"]


def _reproduce(out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "wag_plan", "reproduce", "--out", str(out), *TINY, *extra],
                          capture_output=True, text=True, timeout=600)


def test_reproduce_runs_every_stage_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "run"
    first = _reproduce(out)
    assert first.returncode == 0, first.stderr[-3000:]

    ckpt = out / "checkpoint"
    assert {p.name for p in ckpt.iterdir()} >= {"encoder.pt", "wag.pt", "mlp.pt", "proposal.pt", "episodes.npz",
                                                "provenance.json"}
    provenance = json.loads((ckpt / "provenance.json").read_text())
    assert provenance["command"][:2] == ["wag-plan", "reproduce"]
    assert set(provenance["stages"]) >= {"collect", "train-encoder", "encode", "train", "train-proposal",
                                           "evaluate", "evaluate-cem-policy", "evaluate-policy",
                                           "evaluate-policy-closed-loop",
                                           "evaluate-cem-policy-trust", "evaluate-oracle-cem-policy"}
    assert all(stage["status"] == "finished" for stage in provenance["stages"].values())
    assert all("git_commit" in stage for name, stage in provenance["stages"].items() if name != "assemble")
    assert provenance["dataset"]["stats"]["episodes"] == 5
    # The planner-style episodes were derived, encoded and trained on beside the expert's.
    assert provenance["derived_dataset"]["stats"]["episodes"] == 6
    assert provenance["derived_dataset"]["meta"]["policy"]["name"] == "derived_planner"
    assert provenance["predictor"]["training_log"]["data"]["extra_data"] == [str(out / "data-planner")]
    assert provenance["predictor"]["training_log"]["data"]["extra_windows"] > 0
    assert provenance["evaluate"]["seeds"][0]["episodes"] == 2
    assert provenance["evaluate_policy"]["planner"] == "policy"
    closed = provenance["evaluate_policy_closed_loop"]
    assert closed["planner"] == "policy" and closed["protocol"]["execute_blocks"] == 1
    assert closed["proposal_query"] == {"late_blocks": 1}  # the pipeline's policy is horizon conditioned
    proposal_config = provenance["proposal"]["training_log"]["proposal_config"]
    assert proposal_config["horizon_conditioned"] and proposal_config["width"] == 32
    assert provenance["evaluate_cem_policy"]["planner"] == "cem-policy"
    assert provenance["evaluate_cem_policy_trust"]["cost"]["proposal_weight"] == 3.0
    assert provenance["evaluate_oracle_cem_policy"]["model"] == "oracle"
    # The MLP baseline: the same slots and both datasets, planned with the published CEM.
    mlp = provenance["mlp_baseline"]
    assert mlp["evaluate"]["model"] == "mlp" and mlp["evaluate"]["planner"] == "cem"
    assert mlp["training_log"]["predictor_config"]["predictor"] == "mlp"
    assert mlp["training_log"]["data"]["extra_data"] == [str(out / "data-planner")]
    assert provenance["predictor"]["training_log"]["predictor_config"]["pred_len"] == 5
    assert provenance["predictor"]["training_log"]["predictor_config"]["lambda_mask"] == 0.0
    assert provenance["predictor"]["training_log"]["predictor_config"]["masking"] == "none"
    assert provenance["predictor"]["training_log"]["train_config"]["lr_schedule"] == "cosine"
    assert provenance["versions"]["torch"] == torch.__version__
    # The shipped files load with weights_only=True.
    torch.load(ckpt / "wag.pt", weights_only=True)

    # A second run finds every stage done and re-runs none of them.
    second = _reproduce(out)
    assert second.returncode == 0, second.stderr[-3000:]
    assert second.stdout.count("done earlier, skipped") == 19

    # --rerun-from runs that stage and the later ones again; their old outputs are kept aside.
    third = _reproduce(out, "--rerun-from", "evaluate-policy")
    assert third.returncode == 0, third.stderr[-3000:]
    assert third.stdout.count("done earlier, skipped") == 15
    assert len(list((out / "superseded").glob("*/eval-policy/results.json"))) == 1
    assert (out / "eval-policy" / "results.json").is_file()
    unknown = _reproduce(out, "--rerun-from", "nonsense")
    assert unknown.returncode == 2 and "unknown stage 'nonsense'" in unknown.stderr
    fresh = _reproduce(tmp_path / "fresh", "--rerun-from", "nonsense")
    assert fresh.returncode == 2 and not (tmp_path / "fresh").exists()  # refused before OUT is made


def test_rerun_from_train_forgets_it_the_later_stages_and_the_assembly(tmp_path: Path) -> None:
    from wag_plan.reproduce import ReproduceConfig, StageLog, pipeline_stages, supersede

    out = tmp_path / "run"
    stages = pipeline_stages(ReproduceConfig(), out)
    (out / "predictor").mkdir(parents=True)
    (out / "predictor" / "best.pt").write_text("old")
    (out / "data").mkdir()
    log = StageLog(out / "stages.json")
    for name in [stage.name for stage in stages] + ["assemble"]:
        log.record(name, status="finished")
    moved = supersede(stages, "train", log, out)
    assert (moved / "predictor" / "best.pt").read_text() == "old" and not (out / "predictor").exists()
    assert (out / "data").is_dir()  # collect comes before train: untouched
    kept = set(json.loads((out / "stages.json").read_text()))
    assert kept == {"collect", "data-stats", "derive", "derived-stats", "train-encoder", "encoder-report", "encode",
                    "encode-derived"}


def test_a_negative_loss_weight_is_refused_before_any_stage_runs(tmp_path: Path) -> None:
    refused = _reproduce(tmp_path / "run", "--lambda-mask", "-1")
    assert refused.returncode == 2 and "--lambda-mask and --trust-region-weight must be >= 0" in refused.stderr
    refused = _reproduce(tmp_path / "run", "--lr-final", "2")
    assert refused.returncode == 2 and "--lr-final is a fraction of the base rate, in [0, 1]" in refused.stderr
    assert not (tmp_path / "run").exists()


def test_a_finished_stage_with_other_arguments_is_refused_and_a_copied_folder_is_not(tmp_path: Path) -> None:
    import pytest

    from wag_plan.reproduce import (ReproduceConfig, StageLog, StageSettingsChanged, check_finished_stages,
                                    pipeline_stages, stage_settings)

    out = tmp_path / "run"
    stages = pipeline_stages(ReproduceConfig(), out)
    log = StageLog(tmp_path / "stages.json")
    for stage in stages:
        log.record(stage.name, status="finished", settings=stage_settings(stage.argv, out))
    check_finished_stages(stages, log, out)  # the same arguments: fine
    copy = tmp_path / "copy"  # a copied run folder: its paths moved with it
    check_finished_stages(pipeline_stages(ReproduceConfig(), copy), log, copy)
    changed = pipeline_stages(ReproduceConfig(proposal_epochs=30), out)
    with pytest.raises(StageSettingsChanged, match=r"stage train-proposal finished earlier with other arguments"
                                                   r"(.|\n)*--rerun-from train-proposal"):
        check_finished_stages(changed, log, out)
    del log.entries["collect"]["settings"]  # entries from before settings were recorded are not checked
    check_finished_stages(pipeline_stages(ReproduceConfig(seed=1, proposal_epochs=20), out)[:1], log, out)


def test_rerun_from_keeps_the_dropped_records_and_moves_the_old_provenance_and_copies(tmp_path: Path) -> None:
    from wag_plan.reproduce import ReproduceConfig, StageLog, pipeline_stages, supersede

    out = tmp_path / "run"
    stages = pipeline_stages(ReproduceConfig(), out)
    ckpt = out / "checkpoint"
    ckpt.mkdir(parents=True)
    for name in ("provenance.json", "wag.pt", "proposal.pt", "encoder.pt", "episodes.npz"):
        (ckpt / name).write_text(f"old {name}")
    log = StageLog(out / "stages.json")
    for name in [stage.name for stage in stages] + ["assemble"]:
        log.record(name, status="finished", wall_s=1.0)
    moved = supersede(stages, "train-proposal", log, out)
    assert set(json.loads((moved / "stages.json").read_text())) >= {"train-proposal", "evaluate", "assemble"}
    assert "train" not in json.loads((moved / "stages.json").read_text())
    assert (moved / "checkpoint" / "provenance.json").read_text() == "old provenance.json"
    assert (moved / "checkpoint" / "proposal.pt").is_file() and not (ckpt / "wag.pt").exists()
    assert not (ckpt / "provenance.json").exists()


def test_counts_below_one_are_refused_up_front() -> None:
    import pytest

    from wag_plan.reproduce import ReproduceConfig

    with pytest.raises(ValueError, match=r"must be >= 1: --proposal-width 0, --eval-samples 0"):
        ReproduceConfig(proposal_width=0, eval_samples=0)
    with pytest.raises(ValueError, match="--encoder-minutes and --predictor-minutes must be > 0"):
        ReproduceConfig(encoder_minutes=0)
    with pytest.raises(ValueError, match="--derived-episodes >= 0"):
        ReproduceConfig(derived_episodes=-1)
    with pytest.raises(ValueError, match="--derived-val-episodes >= 1"):
        ReproduceConfig(derived_val_episodes=0)
    with pytest.raises(ValueError, match=r"--mlp-baseline-epochs >= 0 \(0: no MLP baseline\); got -1"):
        ReproduceConfig(mlp_baseline_epochs=-1)
    with pytest.raises(ValueError, match=r"--predictor is one of \('wag', 'cjepa'\), got 'mlp'; the MLP is trained "
                                         r"beside it as the baseline"):
        ReproduceConfig(predictor="mlp")


def test_the_mlp_baseline_trains_on_both_datasets_before_the_assembly_and_zero_epochs_drop_it() -> None:
    from wag_plan.reproduce import ReproduceConfig, pipeline_stages

    out = Path("/tmp/run")
    stages = {s.name: s for s in pipeline_stages(ReproduceConfig(), out)}
    names = list(stages)
    # Trained before export-episodes (the checkpoint is assembled before "evaluate"), evaluated after it.
    assert names.index("train") < names.index("train-mlp") < names.index("export-episodes") \
        < names.index("evaluate") < names.index("evaluate-mlp")
    argv = stages["train-mlp"].argv
    assert argv[argv.index("--predictor") + 1] == "mlp" and argv[argv.index("--epochs") + 1] == "13"
    assert argv[argv.index("--extra-data") + 1] == str(out / "data-planner")
    assert not {"--messages", "--memory-update", "--mlp-width", "--masking"} & set(argv)  # WaG's flags stay out
    evaluate = stages["evaluate-mlp"].argv
    assert evaluate[evaluate.index("--model") + 1] == "mlp" and "--planner" not in evaluate
    none = {s.name for s in pipeline_stages(ReproduceConfig(mlp_baseline_epochs=0), out)}
    assert not {"train-mlp", "evaluate-mlp"} & none


def test_no_derived_episodes_drops_their_stages_and_the_extra_data() -> None:
    from wag_plan.reproduce import ReproduceConfig, pipeline_stages

    out = Path("/tmp/run")
    plain = pipeline_stages(ReproduceConfig(derived_episodes=0), out)
    assert not {"derive", "derived-stats", "encode-derived"} & {s.name for s in plain}
    assert "--extra-data" not in next(s for s in plain if s.name == "train").argv
    names = [s.name for s in pipeline_stages(ReproduceConfig(), out)]
    assert names.index("collect") < names.index("derive") < names.index("encode") < names.index("encode-derived") \
        < names.index("train")


def test_edge_messages_reach_the_train_stage_and_the_default_keeps_its_arguments(tmp_path: Path) -> None:
    import pytest

    from wag_plan.reproduce import ReproduceConfig, pipeline_stages

    def train_argv(cfg: ReproduceConfig) -> list[str]:
        return next(stage.argv for stage in pipeline_stages(cfg, tmp_path) if stage.name == "train")

    assert "--messages" not in train_argv(ReproduceConfig(messages="node"))  # the argv of runs made before the flag
    edge = train_argv(ReproduceConfig(messages="edge"))
    assert edge[edge.index("--messages") + 1] == "edge"
    with pytest.raises(ValueError, match="--predictor wag only"):
        ReproduceConfig(messages="edge", predictor="cjepa")


def test_the_node_update_width_and_rates_reach_the_train_stage_only_when_set(tmp_path: Path) -> None:
    import pytest

    from wag_plan.reproduce import ReproduceConfig, pipeline_stages

    def train_argv(cfg: ReproduceConfig) -> list[str]:
        return next(stage.argv for stage in pipeline_stages(cfg, tmp_path) if stage.name == "train")

    paper = train_argv(ReproduceConfig(memory_update="gru", messages="node", mlp_width=128,
                                       lr_predictor=5e-4, lr_action=5e-4))
    for flag in ("--memory-update", "--messages", "--mlp-width", "--lr-predictor", "--lr-action"):
        assert flag not in paper  # the argv of runs made before the flags
    argv = train_argv(ReproduceConfig())  # the shipped recipe
    given = {flag: argv[argv.index(flag) + 1] for flag in
             ("--memory-update", "--messages", "--mlp-width", "--lr-predictor", "--lr-action")}
    assert given == {"--memory-update": "residual", "--messages": "typed", "--mlp-width": "256",
                     "--lr-predictor": "0.001", "--lr-action": "0.001"}
    with pytest.raises(ValueError, match="--predictor wag only"):
        ReproduceConfig(memory_update="residual", messages="node", predictor="cjepa")
    with pytest.raises(ValueError, match="--mlp-width"):
        ReproduceConfig(mlp_width=0)


def test_reproduce_cjepa_from_the_cli_leaves_wags_node_update_out() -> None:
    import argparse

    import pytest

    from wag_plan.reproduce import _config_from_args, pipeline_stages, register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    cjepa = _config_from_args(parser.parse_args(["reproduce", "--out", "x", "--predictor", "cjepa"]))
    assert (cjepa.messages, cjepa.memory_update) == ("node", "gru")
    cjepa_train = next(s.argv for s in pipeline_stages(cjepa, Path("x")) if s.name == "train")
    for flag in ("--messages", "--memory-update", "--mlp-width", "--lr-predictor", "--lr-action"):
        assert flag not in cjepa_train  # C-JEPA keeps its own width (2048) and rates
    with pytest.raises(ValueError, match="--mlp-width set WaG's node"):
        _config_from_args(parser.parse_args(["reproduce", "--out", "x", "--predictor", "cjepa", "--mlp-width", "64"]))
    wag = _config_from_args(parser.parse_args(["reproduce", "--out", "x"]))
    assert (wag.messages, wag.memory_update, wag.encoder_kind) == ("typed", "residual", "pose")


def test_a_failed_call_keeps_its_wall_time_in_the_stage_total(tmp_path: Path) -> None:
    import pytest

    from wag_plan.reproduce import Stage, StageFailed, StageLog, run_stage

    log = StageLog(tmp_path / "stages.json")
    with pytest.raises(StageFailed, match="stage probe failed"):
        run_stage(Stage("probe", ["evaluate", "--checkpoint", str(tmp_path / "missing")]), log, tmp_path)
    entry = json.loads((tmp_path / "stages.json").read_text())["probe"]
    assert entry["status"] == "started" and entry["attempts"][0]["ended"].startswith("failed")
    failed_s = entry["attempts"][0]["wall_s"]
    assert failed_s > 0 and entry["total_wall_s"] == failed_s
    run_stage(Stage("probe", ["--help"]), log, tmp_path)  # the call that finishes it
    entry = json.loads((tmp_path / "stages.json").read_text())["probe"]
    assert entry["status"] == "finished" and [a["ended"] for a in entry["attempts"]][1] == "finished"
    assert entry["wall_s"] == entry["attempts"][1]["wall_s"]  # the finishing call's, as before
    assert entry["total_wall_s"] == pytest.approx(failed_s + entry["wall_s"], abs=0.11)
