"""`wag-plan lab aggregate`: rounds of record, encode, fine-tune, assemble on a tiny checkpoint."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from wag_plan.lab.aggregate import AggregateConfig, aggregate_stages
from wag_plan.cli import main
from helpers_eval import encoded_scripted_checkpoint

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def trained_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A scripted dataset and a tiny checkpoint whose wag.pt was trained on it (as a shipped one is)."""
    root = tmp_path_factory.mktemp("agg")
    data, ckpt = encoded_scripted_checkpoint(root, train_episodes=4)
    assert main(["train", "--data", str(data), "--out", str(root / "base"), "--epochs", "1", "--batch-size", "8",
                 "--mlp-width", "32", "--pred-len", "5", "--device", "cpu", "--no-progress"]) == 0
    shutil.copyfile(root / "base" / "best.pt", ckpt / "wag.pt")
    return data, ckpt


def _command(data: Path, ckpt: Path, out: Path, rounds: int = 2) -> list[str]:
    return ["lab", "aggregate", "--checkpoint", str(ckpt), "--data", str(data), "--out", str(out), "--rounds", str(rounds),
            "--seeds-per-round", "1", "--episodes-per-seed", "3", "--samples", "8", "--iterations", "2",
            "--epochs-per-round", "1", "--batch-size", "8", "--extra-repeat", "2", "--eval-seeds", "0",
            "--device", "cpu", "--threads", "1"]


def test_rounds_fine_tune_on_every_recorded_set_so_far_and_resume(trained_checkpoint: tuple[Path, Path],
                                                                 tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture) -> None:
    data, ckpt = trained_checkpoint
    out = tmp_path / "agg"
    assert main(_command(data, ckpt, out)) == 0
    assert "success on each round's train problems" in capsys.readouterr().out
    stages = json.loads((out / "stages.json").read_text())
    assert all(entry["status"] == "finished" for entry in stages.values())
    second = json.loads((out / "ft_r2" / "log.json").read_text())["data"]
    assert second["extra_data"] == [str(out / "rec_r1"), str(out / "rec_r2")]
    assert second["init_from"] == str(out / "ft_r1" / "best.pt")
    # Round 2 planned with round 1's checkpoint, which holds round 1's predictor and the rest unchanged.
    assert "--checkpoint" in stages["record-r2"]["argv"]
    assert stages["record-r2"]["argv"][stages["record-r2"]["argv"].index("--checkpoint") + 1] == str(out / "ckpt_r1")
    for k in (1, 2):
        assert (out / f"ckpt_r{k}" / "wag.pt").read_bytes() == (out / f"ft_r{k}" / "best.pt").read_bytes()
        assert (out / f"ckpt_r{k}" / "encoder.pt").read_bytes() == (ckpt / "encoder.pt").read_bytes()
    # The fine-tuned predictor keeps the starting one's model config (--config-from), not the defaults.
    config = torch.load(out / "ft_r2" / "best.pt", weights_only=True)["config"]
    assert config == torch.load(ckpt / "wag.pt", weights_only=True)["config"] and config["mlp_width"] == 32
    summary = json.loads((out / "summary.json").read_text())
    assert [r["round"] for r in summary["rounds"]] == [1, 2]
    assert all(0.0 <= r["train_problems_success_rate"] <= 1.0 for r in summary["rounds"])
    final = json.loads((out / "eval" / "results.json").read_text())
    assert summary["evaluate"]["mean_success_rate"] == final["mean_success_rate"]
    # The same command again resumes: every stage is skipped and nothing changes.
    before = (out / "ckpt_r2" / "wag.pt").read_bytes()
    assert main(_command(data, ckpt, out)) == 0
    assert capsys.readouterr().out.count("done earlier, skipped") == len(stages) - 2  # the assemblies are silent
    assert (out / "ckpt_r2" / "wag.pt").read_bytes() == before
    # Each round's checkpoint says how its predictor was made, not what the starting one's provenance says.
    provenance = json.loads((out / "ckpt_r2" / "provenance.json").read_text())
    assert provenance["made_by"] == "wag-plan lab aggregate" and provenance["round"] == 2
    assert set(provenance["stages"]) == {"export", *(f"{s}-r{k}" for s in ("record", "encode", "train", "assemble")
                                                     for k in (1, 2))}
    assert provenance["predictor"]["training_log"]["data"]["init_from"] == str(out / "ft_r1" / "best.pt")
    # A record stage killed after its dataset was written, before the log said so, is done, not rerun
    # (evaluate never overwrites a finished record).
    log = json.loads((out / "stages.json").read_text())
    log["record-r2"]["status"] = "started"
    (out / "stages.json").write_text(json.dumps(log))
    assert main(_command(data, ckpt, out)) == 0
    assert "record-r2: its dataset and results were written by the last call" in capsys.readouterr().out
    assert json.loads((out / "stages.json").read_text())["record-r2"]["status"] == "finished"
    # Other settings for stages that already ran are refused, naming the stage and what to do instead.
    assert main(_command(data, ckpt, out, rounds=3)) == 2
    err = capsys.readouterr().err
    assert "stage export finished earlier with other arguments" in err and "start another --out" in err


def test_each_round_plans_on_seeds_of_its_own() -> None:
    cfg = AggregateConfig(rounds=3, first_seed=100, seeds_per_round=2)
    assert [cfg.round_seeds(k) for k in (1, 2, 3)] == [[100, 101], [102, 103], [104, 105]]
    stages = aggregate_stages(cfg, Path("ckpt"), Path("data"), Path("out"))
    export = stages[0].argv
    assert export[export.index("--window-seeds") + 1:export.index("--window-episodes")] == \
        ["100", "101", "102", "103", "104", "105"]
    assert export[export.index("--split") + 1] == "train"  # never the evaluation episodes
    with pytest.raises(ValueError, match="--rounds 0"):
        AggregateConfig(rounds=0)


def test_the_closed_loop_planner_flags_reach_the_record_and_evaluate_stages() -> None:
    cfg = AggregateConfig(rounds=1, planner="icem-policy", iterations=20, proposal_weight=3.0, execute_blocks=1,
                          cost_over="min", within_budget=True)
    stages = {stage.name: stage.argv for stage in aggregate_stages(cfg, Path("ckpt"), Path("data"), Path("out"))}
    for name in ("record-r1", "evaluate"):
        argv = stages[name]
        assert argv[argv.index("--planner") + 1] == "icem-policy"
        for flag, value in (("--iterations", "20"), ("--proposal-weight", "3.0"), ("--execute-blocks", "1"),
                            ("--cost-over", "min")):
            assert argv[argv.index(flag) + 1] == value
        assert "--within-budget" in argv
    # Left out, evaluate's defaults (the published protocol) hold: no flag is passed.
    plain = aggregate_stages(AggregateConfig(rounds=1), Path("ckpt"), Path("data"), Path("out"))
    assert not {"--proposal-weight", "--execute-blocks", "--cost-over", "--within-budget",
                "--record-past-success"} & set(plain[1].argv)
    past = {stage.name: stage.argv for stage in aggregate_stages(AggregateConfig(rounds=1, record_past_success=True),
                                                                 Path("ckpt"), Path("data"), Path("out"))}
    assert "--record-past-success" in past["record-r1"] and "--record-past-success" not in past["evaluate"]
    with pytest.raises(ValueError, match="--execute-blocks 0"):
        AggregateConfig(execute_blocks=0)
    with pytest.raises(ValueError, match="--cost-over"):
        AggregateConfig(cost_over="mean")
    with pytest.raises(ValueError, match="--proposal-weight"):
        AggregateConfig(proposal_weight=-1.0)


def test_a_checkpoint_without_a_predictor_or_data_is_refused(trained_checkpoint: tuple[Path, Path], tmp_path: Path,
                                                             capsys: pytest.CaptureFixture) -> None:
    data, ckpt = trained_checkpoint
    partial = tmp_path / "partial"
    shutil.copytree(ckpt, partial)
    (partial / "wag.pt").unlink()
    assert main(_command(data, partial, tmp_path / "out")) == 2
    assert "lacks wag.pt" in capsys.readouterr().err
    assert main(_command(tmp_path / "nowhere", ckpt, tmp_path / "out")) == 2
    assert "no meta.json" in capsys.readouterr().err
    unencoded = tmp_path / "unencoded"
    shutil.copytree(data, unencoded, ignore=shutil.ignore_patterns("slots"))
    assert main(_command(unencoded, ckpt, tmp_path / "out")) == 2
    assert "has no slot cache" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([*_command(data, ckpt, tmp_path / "out"), "--device", "cuda:0"])  # the stages take auto|cpu|cuda
    assert not (tmp_path / "out").exists()


def test_a_run_goes_on_from_another_with_its_recordings(trained_checkpoint: tuple[Path, Path], tmp_path: Path,
                                                        capsys: pytest.CaptureFixture) -> None:
    data, ckpt = trained_checkpoint
    first = tmp_path / "first"
    assert main(_command(data, ckpt, first, rounds=1)) == 0
    # Round 2, as a run of its own: from the first run's checkpoint, its problems' seeds past the first's,
    # trained on the first run's recorded set and its own.
    second = tmp_path / "second"
    assert main([*_command(data, first / "ckpt_r1", second, rounds=1), "--first-seed", "101",
                 "--prior-recordings", str(first / "rec_r1")]) == 0
    log = json.loads((second / "ft_r1" / "log.json").read_text())["data"]
    assert log["extra_data"] == [str(first / "rec_r1"), str(second / "rec_r1")]
    assert log["init_from"] == str(first / "ckpt_r1" / "wag.pt")
    provenance = json.loads((second / "ckpt_r1" / "provenance.json").read_text())
    assert provenance["config"]["prior_recordings"] == [str(first / "rec_r1")]
    capsys.readouterr()
    # Refused up front: a folder that is no recorded set, one without the encoder's slots, one named twice.
    for prior, message in ((tmp_path / "nowhere", "is no recorded dataset"),
                           (first / "rec_r1", "names a set twice")):
        args = [str(prior)] * (2 if message == "names a set twice" else 1)
        assert main([*_command(data, first / "ckpt_r1", tmp_path / "third", rounds=1),
                     "--prior-recordings", *args]) == 2
        assert message in capsys.readouterr().err
    unencoded = tmp_path / "unencoded"
    shutil.copytree(first / "rec_r1", unencoded, ignore=shutil.ignore_patterns("slots"))
    assert main([*_command(data, first / "ckpt_r1", tmp_path / "third", rounds=1),
                 "--prior-recordings", str(unencoded)]) == 2
    assert "--prior-recordings" in capsys.readouterr().err
    assert not (tmp_path / "third").exists()
