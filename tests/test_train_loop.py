"""`wag-plan train` on a tiny fake dataset: learning, exact resume, checkpoints, logs, refusals."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from test_train_data import FAKE_HASH, make_fake_dataset
from wag_plan.cli import main
from wag_plan.model import CJepaConfig, WagConfig, load_predictor
from wag_plan.model.checkpoint import build_predictor
from wag_plan.model.normalization import NormStats
from wag_plan.training.config import TrainConfig
from wag_plan.training.data import SplitWindows, open_slot_cache
from wag_plan.training.distributed import Distributed
from wag_plan.training.loop import TrainOptions, base_learning_rates, evaluate, rollout_loss, train

TINY = WagConfig(mlp_width=32)
TINY_FLAGS = ["--mlp-width", "32", "--no-progress", "--device", "cpu"]


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_fake_dataset(tmp_path_factory.mktemp("fake") / "data")


def _options(data_dir: Path, out: Path, epochs: int, resume: bool = False, **train: float | str) -> TrainOptions:
    return TrainOptions(data_dir=data_dir, out_dir=out, model=TINY,
                        train=TrainConfig(epochs=epochs, batch_size=32, **train), device="cpu", resume=resume,
                        progress=False)


def test_a_tiny_run_lowers_the_validation_loss(data_dir: Path, tmp_path: Path) -> None:
    summary = train(_options(data_dir, tmp_path / "run", epochs=4, lr_predictor=2e-3, lr_proprio=2e-3))
    # The freshly initialised model's validation loss, measured the same way.
    torch.manual_seed(0)
    fresh = build_predictor(TINY)
    cache = open_slot_cache(data_dir, FAKE_HASH, 4, 128)
    stats = NormStats.from_dataset_meta(json.loads((data_dir / "meta.json").read_text()), 5)
    val = SplitWindows(data_dir, "val", cache["val"], 6, 5, stats.with_slot_statistics(cache["train"]))
    before = evaluate(fresh, val, 32, Distributed(0, 1, torch.device("cpu")), seed=0)[0]
    assert summary.best_val_loss < 0.7 * before
    assert summary.history[-1]["val_loss"] < summary.history[0]["val_loss"]


def test_resume_continues_exactly(data_dir: Path, tmp_path: Path) -> None:
    straight = train(_options(data_dir, tmp_path / "straight", epochs=3))
    train(_options(data_dir, tmp_path / "split", epochs=2))
    resumed = train(_options(data_dir, tmp_path / "split", epochs=3, resume=True))
    keys = ("train_loss", "val_loss", "val_mask", "val_futu")
    assert [[row[k] for k in keys] for row in resumed.history] == [[row[k] for k in keys] for row in straight.history]
    a = torch.load(tmp_path / "straight" / "last.pt", weights_only=True)["state_dict"]
    b = torch.load(tmp_path / "split" / "last.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(a[name], b[name]) for name in a)


def test_cli_run_writes_checkpoints_and_logs(data_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "cli"
    assert main(["train", "--data", str(data_dir), "--out", str(out), "--epochs", "2", "--batch-size", "32",
                 *TINY_FLAGS]) == 0
    summary = capsys.readouterr().out.strip().splitlines()[-1]
    assert summary.startswith("wag-plan train: wag predictor, 2/2 epochs") and "best.pt" in summary
    rows = list(csv.DictReader((out / "log.csv").open()))
    assert [int(r["epoch"]) for r in rows] == [1, 2]
    log = json.loads((out / "log.json").read_text())
    assert log["data"]["encoder_hash"] == FAKE_HASH and len(log["epochs"]) == 2
    best = torch.load(out / "best.pt", weights_only=True)
    assert best["kind"] == "predictor" and best["config"] == TINY.to_dict() and "training" not in best
    assert len(best["norm_stats"]["action_mean"]) == 10 and len(best["norm_stats"]["proprio_std"]) == 4
    loaded = load_predictor(out / "best.pt", requested=TINY)
    assert loaded.epoch == log["best_epoch"] and loaded.encoder_hash == FAKE_HASH

    # The same --out again without --resume is refused; a resume asking for another model is refused.
    assert main(["train", "--data", str(data_dir), "--out", str(out), "--epochs", "2", "--batch-size", "32",
                 *TINY_FLAGS]) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(["train", "--data", str(data_dir), "--out", str(out), "--epochs", "3", "--batch-size", "32",
                 *TINY_FLAGS, "--masking", "temporal", "--resume"]) == 2
    err = capsys.readouterr().err
    assert "different config" in err and "'masking': ('centrality', 'temporal')" in err


def test_cli_refuses_flags_of_the_other_predictor_and_a_too_small_split(data_dir: Path, tmp_path: Path,
                                                                        capsys: pytest.CaptureFixture) -> None:
    assert main(["train", "--data", str(data_dir), "--predictor", "cjepa", "--graph", "knn", *TINY_FLAGS]) == 2
    assert "--graph do not apply to --predictor cjepa" in capsys.readouterr().err
    assert main(["train", "--data", str(data_dir), "--out", str(tmp_path / "x"), "--batch-size", "100000",
                 *TINY_FLAGS]) == 2
    assert "fewer than one batch" in capsys.readouterr().err


def test_cjepa_trains_through_the_cli(data_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "cjepa"
    assert main(["train", "--data", str(data_dir), "--predictor", "cjepa", "--out", str(out), "--epochs", "1",
                 "--batch-size", "64", "--depth", "1", "--heads", "4", "--mlp-width", "64", "--no-progress",
                 "--device", "cpu"]) == 0
    assert load_predictor(out / "best.pt").raw["config"]["predictor"] == "cjepa"


def test_max_minutes_cuts_the_epoch_and_still_checkpoints(data_dir: Path, tmp_path: Path) -> None:
    options = _options(data_dir, tmp_path / "budget", epochs=5)
    summary = train(TrainOptions(**{**options.__dict__, "max_minutes": 0.0}))
    assert summary.stopped_early and len(summary.history) == 1
    assert summary.history[0]["partial"] and summary.history[0]["batches"] == 1
    assert (tmp_path / "budget" / "best.pt").is_file() and (tmp_path / "budget" / "last.pt").is_file()


def test_max_minutes_is_the_runs_total_so_a_resume_does_not_restart_the_budget(data_dir: Path,
                                                                              tmp_path: Path) -> None:
    options = _options(data_dir, tmp_path / "total", epochs=4)
    first = train(_options(data_dir, tmp_path / "total", epochs=2))
    spent_min = sum(row["seconds"] for row in first.history) / 60
    # Resumed with a total budget the first call already spent: no epoch more, nothing rewritten.
    before = (tmp_path / "total" / "last.pt").read_bytes()
    again = train(TrainOptions(**{**options.__dict__, "resume": True, "max_minutes": 0.5 * spent_min}))
    assert len(again.history) == 2 and again.stopped_early
    assert (tmp_path / "total" / "last.pt").read_bytes() == before
    # With budget left, it goes on.
    more = train(TrainOptions(**{**options.__dict__, "resume": True, "max_minutes": 100 * spent_min + 1}))
    assert len(more.history) == 4 and not more.stopped_early


def test_cosine_schedule_factor_falls_from_one_to_lr_final() -> None:
    cfg = TrainConfig(epochs=4, lr_schedule="cosine", lr_final=0.1)
    factors = [cfg.lr_factor(epoch, step, 10) for epoch in range(1, 5) for step in range(10)]
    assert factors[0] == pytest.approx(1.0)
    assert all(a > b for a, b in zip(factors, factors[1:]))
    assert cfg.lr_factor(4, 10, 10) == pytest.approx(0.1)  # the end of the last epoch
    assert cfg.lr_factor(3, 0, 10) == pytest.approx(0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * 0.5)))
    assert TrainConfig().lr_factor(3, 5, 10) == 1.0  # the paper's constant rates
    with pytest.raises(ValueError, match="lr_schedule"):
        TrainConfig(lr_schedule="linear")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="lr_final"):
        TrainConfig(lr_final=1.5)


def test_cosine_run_ends_at_the_final_rate_and_resumes_exactly(data_dir: Path, tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    schedule = {"lr_schedule": "cosine", "lr_final": 0.2}
    straight = train(_options(data_dir, tmp_path / "straight", epochs=3, **schedule))
    last = torch.load(tmp_path / "straight" / "last.pt", weights_only=True)["training"]["optimizer"]
    rates = {group["name"]: group["lr"] for group in last["param_groups"]}
    cfg = TrainConfig()
    # The last step's rate: just above lr_final x base (the schedule reaches it after the last step).
    assert 0.2 * cfg.lr_predictor < rates["predictor"] < 0.25 * cfg.lr_predictor
    assert 0.2 * cfg.lr_proprio < rates["proprio_encoder"] < 0.25 * cfg.lr_proprio
    train(_options(data_dir, tmp_path / "split", epochs=3, **schedule))
    # A cosine run's epoch count sets its rates, so resuming with another is refused ...
    with pytest.raises(ValueError, match="different config"):
        train(_options(data_dir, tmp_path / "split", epochs=4, resume=True, **schedule))
    # ... and a run killed after 2 epochs resumes onto exactly the straight run's curve.
    import wag_plan.training.loop as loop
    real_evaluate, calls = loop.evaluate, []

    def evaluate_then_die(*args: object, **kwargs: object) -> list[float]:
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt  # during epoch 3's validation, after epoch 2's checkpoint
        return real_evaluate(*args, **kwargs)

    monkeypatch.setattr(loop, "evaluate", evaluate_then_die)
    with pytest.raises(KeyboardInterrupt):
        train(_options(data_dir, tmp_path / "killed", epochs=3, **schedule))
    monkeypatch.setattr(loop, "evaluate", real_evaluate)
    resumed = train(_options(data_dir, tmp_path / "killed", epochs=3, resume=True, **schedule))
    assert [row["val_loss"] for row in resumed.history] == [row["val_loss"] for row in straight.history]


def test_val_rollout_is_the_unmasked_planner_rollout(data_dir: Path) -> None:
    cache = open_slot_cache(data_dir, FAKE_HASH, 4, 128)
    stats = NormStats.from_dataset_meta(json.loads((data_dir / "meta.json").read_text()), 5)
    val = SplitWindows(data_dir, "val", cache["val"], 6, 5, stats.with_slot_statistics(cache["train"]))
    ctx = Distributed(0, 1, torch.device("cpu"))
    torch.manual_seed(0)
    unmasked = build_predictor(WagConfig(mlp_width=32, masking="none"))
    # Nothing masked: the training step's L_futu is the planner's rollout loss, so validation reuses it.
    assert unmasked.future_loss_is_rollout_loss
    window = val.batch(np.arange(32))
    with torch.no_grad():
        assert float(rollout_loss(unmasked, window)) == pytest.approx(float(unmasked(window).futu), rel=1e-6)
    total, mask, futu, rollout = evaluate(unmasked, val, 32, ctx, seed=0)
    assert rollout == futu
    torch.manual_seed(0)
    masked = build_predictor(TINY)  # centrality masking hides one slot of the history
    assert not masked.future_loss_is_rollout_loss
    assert abs(evaluate(masked, val, 32, ctx, seed=0)[3] - evaluate(masked, val, 32, ctx, seed=0)[2]) > 1e-4
    # Random graphs are drawn anew by each call, so the two losses differ there too.
    assert not build_predictor(WagConfig(mlp_width=32, masking="none", graph="uniform-iid")).future_loss_is_rollout_loss
    assert not build_predictor(CJepaConfig(depth=1, n_heads=4, mlp_width=32)).future_loss_is_rollout_loss


def test_log_has_the_rollout_column(data_dir: Path, tmp_path: Path) -> None:
    train(_options(data_dir, tmp_path / "run", epochs=1))
    row = next(csv.DictReader((tmp_path / "run" / "log.csv").open()))
    assert float(row["val_rollout"]) > 0


def test_max_episodes_is_logged_and_a_resume_must_keep_it(data_dir: Path, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "prefix"
    args = ["train", "--data", str(data_dir), "--out", str(out), "--batch-size", "32", *TINY_FLAGS]
    assert main([*args, "--epochs", "1", "--max-episodes", "3"]) == 0
    assert json.loads((out / "log.json").read_text())["data"]["max_episodes"] == 3
    assert main([*args, "--epochs", "2", "--max-episodes", "2", "--resume"]) == 2
    assert "'max_episodes': (3, 2)" in capsys.readouterr().err


def test_bfloat16_training_learns_keeps_float32_weights_and_resumes_only_in_its_precision(
        data_dir: Path, tmp_path: Path) -> None:
    fp32 = train(_options(data_dir, tmp_path / "fp32", epochs=2, lr_predictor=2e-3, lr_proprio=2e-3))
    bf16 = train(_options(data_dir, tmp_path / "bf16", epochs=2, lr_predictor=2e-3, lr_proprio=2e-3,
                          precision="bfloat16"))
    saved = torch.load(tmp_path / "bf16" / "last.pt", weights_only=True)
    assert saved["training"]["train_config"]["precision"] == "bfloat16"
    assert all(t.dtype == torch.float32 for t in saved["state_dict"].values() if t.is_floating_point())
    # Autocast really ran: the same seed and batches give other weights than float32's ...
    fp32_weights = torch.load(tmp_path / "fp32" / "last.pt", weights_only=True)["state_dict"]
    assert any(not torch.equal(fp32_weights[k], v) for k, v in saved["state_dict"].items())
    # ... and learn as far, within a loose margin (the validation itself runs in float32).
    assert bf16.history[-1]["val_loss"] < 1.2 * fp32.history[-1]["val_loss"]
    assert bf16.history[-1]["val_loss"] < bf16.history[0]["val_loss"] * 1.05
    with pytest.raises(ValueError, match="different config"):
        train(_options(data_dir, tmp_path / "bf16", epochs=2, resume=True))


@pytest.mark.parametrize("field", ["precision", "epoch_batches"])
def test_a_run_saved_before_a_training_field_existed_resumes_with_its_default(data_dir: Path, tmp_path: Path,
                                                                             field: str) -> None:
    """Runs saved before --precision trained in float32, before --epoch-batches whole epochs."""
    train(_options(data_dir, tmp_path / "old", epochs=1))
    path = tmp_path / "old" / "last.pt"
    checkpoint = torch.load(path, weights_only=True)
    del checkpoint["training"]["train_config"][field]
    torch.save(checkpoint, path)
    resumed = train(_options(data_dir, tmp_path / "old", epochs=2, resume=True))
    assert len(resumed.history) == 2 and resumed.history[1]["batches"] == resumed.history[0]["batches"]


def test_an_unknown_precision_is_refused_by_name() -> None:
    with pytest.raises(ValueError, match="precision must be one of"):
        TrainConfig(precision="float16")


def test_epoch_batches_caps_every_epoch_and_a_resume_must_keep_it(data_dir: Path, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture) -> None:
    whole = train(_options(data_dir, tmp_path / "whole", epochs=1))
    capped = train(_options(data_dir, tmp_path / "capped", epochs=2, epoch_batches=2))
    assert whole.history[0]["batches"] > 2
    assert [row["batches"] for row in capped.history] == [2, 2]
    out = tmp_path / "cli"
    args = ["train", "--data", str(data_dir), "--out", str(out), "--batch-size", "32", *TINY_FLAGS]
    assert main([*args, "--epochs", "1", "--epoch-batches", "3"]) == 0
    assert json.loads((out / "log.json").read_text())["train_config"]["epoch_batches"] == 3
    assert main([*args, "--epochs", "2", "--epoch-batches", "4", "--resume"]) == 2
    assert "'epoch_batches': (3, 4)" in capsys.readouterr().err
    with pytest.raises(ValueError, match="epoch_batches must be >= 1"):
        TrainConfig(epoch_batches=0)
    too_many = whole.history[0]["batches"] + 1
    with pytest.raises(ValueError, match=f"--epoch-batches {too_many} is more than the {too_many - 1} full batches"):
        train(_options(data_dir, tmp_path / "too_many", epochs=1, epoch_batches=too_many))


def test_the_cosine_schedule_spans_the_capped_epochs(data_dir: Path, tmp_path: Path) -> None:
    cfg_flags = dict(lr_schedule="cosine", lr_final=0.05, epoch_batches=2)
    capped = train(_options(data_dir, tmp_path / "run", epochs=2, **cfg_flags))
    assert capped.history[-1]["batches"] == 2
    cfg = TrainConfig(epochs=2, batch_size=32, **cfg_flags)
    saved = torch.load(tmp_path / "run" / "last.pt", weights_only=True)["training"]["optimizer"]
    # The last step (epoch 2, step 1) of a capped epoch of 2: the uncapped count would give another rate.
    base = base_learning_rates(cfg)
    for group in saved["param_groups"]:
        assert math.isclose(group["lr"], base[group["name"]] * cfg.lr_factor(2, 1, 2), rel_tol=1e-9)
