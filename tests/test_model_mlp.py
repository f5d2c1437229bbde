"""The residual MLP baseline: it learns a linear push, its rollout is causal over candidate blocks,
its checkpoints round-trip and refuse another token layout, `train --predictor mlp` refuses the
other predictors' flags by name and resumes exactly."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from test_train_data import make_fake_dataset
from wag_plan.atomic_io import save_torch_atomic
from wag_plan.cli import main
from wag_plan.model import MlpConfig, NormStats, WindowBatch, build_predictor, checkpoint_dict, load_predictor
from wag_plan.training.config import TrainConfig
from wag_plan.training.loop import TrainOptions, train

DIM = 8
TINY = MlpConfig(slot_dim=DIM, width=64, hidden_layers=2, pred_len=3)
STATS = NormStats((0.0,) * 10, (1.0,) * 10, (0.0,) * 4, (1.0,) * 4, slot_mean=(0.0,) * (4 * DIM), slot_std=1.0)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _linear_push(batch: int, frames: int, generator: torch.Generator) -> WindowBatch:
    """Windows of a linear world: each action block moves the agent slot and the agent proprio by
    a fixed linear map of the block, and the block slot by half of it (a push); the other slots stay."""
    g = torch.Generator().manual_seed(123)  # the world's maps, the same in every batch
    to_slot = torch.randn(10, DIM, generator=g) * 0.3
    to_xy = torch.randn(10, 2, generator=g) * 0.3
    slots = [torch.randn(batch, 4, DIM, generator=generator)]
    proprio = [torch.randn(batch, 4, generator=generator)]
    actions = torch.randn(batch, frames - 1, 10, generator=generator)
    for t in range(frames - 1):
        move = actions[:, t] @ to_slot
        step = torch.zeros(batch, 4, DIM)
        step[:, 3], step[:, 2] = move, 0.5 * move
        slots.append(slots[-1] + step)
        proprio.append(proprio[-1] + torch.cat([actions[:, t] @ to_xy, torch.zeros(batch, 2)], dim=-1))
    return WindowBatch(torch.stack(slots, 1), torch.stack(proprio, 1), actions)


def test_the_mlp_learns_a_linear_push_far_below_copying_the_last_frame() -> None:
    torch.manual_seed(0)
    model = build_predictor(TINY)
    data = torch.Generator().manual_seed(0)
    val = _linear_push(256, 1 + TINY.pred_len, torch.Generator().manual_seed(99))
    with torch.no_grad():
        copy_last = float(model(val).futu)  # the last layer starts at zero: the model copies the last frame
        history = val.slots[:, :1].expand_as(val.slots[:, 1:])
        proprio = val.proprio[:, :1].expand_as(val.proprio[:, 1:])
        expected = float(((history - val.slots[:, 1:]) ** 2).mean() + ((proprio - val.proprio[:, 1:]) ** 2).mean())
    assert copy_last == pytest.approx(expected, rel=1e-5)
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    for _ in range(300):
        loss = model(_linear_push(64, 1 + TINY.pred_len, data)).total
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        learned = float(model(val).futu)
    assert learned < 0.05 * copy_last, (learned, copy_last)


def test_earlier_frames_do_not_depend_on_later_candidate_blocks() -> None:
    torch.manual_seed(0)
    model = build_predictor(MlpConfig(slot_dim=DIM, width=32, hidden_layers=2))
    with torch.no_grad():
        for param in model.parameters():  # off the zero-initialised last layer
            param.add_(torch.randn_like(param) * 0.1)
    slots, proprio, none = torch.randn(1, 1, 4, DIM), torch.randn(1, 1, 4), torch.zeros(1, 0, 10)
    candidates = torch.randn(5, 4, 10)
    for block in range(4):
        changed = candidates.clone()
        changed[:, block] += 3.0
        with torch.no_grad():
            a, b = model.rollout(slots, proprio, none, candidates), model.rollout(slots, proprio, none, changed)
        torch.testing.assert_close(a.slots[:, :block], b.slots[:, :block])
        torch.testing.assert_close(a.proprio[:, :block], b.proprio[:, :block])
        assert not torch.allclose(a.slots[:, block], b.slots[:, block])


def test_save_load_round_trip_with_weights_only_and_the_config_check(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = build_predictor(TINY).eval()
    path = tmp_path / "mlp.pt"
    save_torch_atomic(path, checkpoint_dict(model, STATS, "somehash", epoch=2, val_loss=0.25))
    raw = torch.load(path, weights_only=True)
    assert raw["config"] == TINY.to_dict() and raw["config"]["predictor"] == "mlp"
    loaded = load_predictor(path, requested=TINY)
    assert loaded.epoch == 2 and loaded.stats == STATS and type(loaded.predictor) is type(model)
    assert all(torch.equal(loaded.predictor.state_dict()[k], v) for k, v in model.state_dict().items())
    with pytest.raises(ValueError, match="different config"):
        load_predictor(path, requested=MlpConfig(slot_dim=DIM, width=32, hidden_layers=2, pred_len=3))


def test_a_checkpoint_of_another_token_layout_is_refused_on_load(tmp_path: Path) -> None:
    path = tmp_path / "mlp.pt"
    save_torch_atomic(path, checkpoint_dict(build_predictor(TINY), STATS, "somehash", epoch=0, val_loss=0.0))
    assert load_predictor(path, token_layout=(4, DIM)).predictor.config.slot_dim == DIM
    with pytest.raises(ValueError, match=rf"trained on tokens of 4 slots x {DIM}, but these are 4 x 128"):
        load_predictor(path, token_layout=(4, 128))


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_fake_dataset(tmp_path_factory.mktemp("fake") / "data")


@pytest.mark.parametrize("flags, named", [(["--lambda-mask", "0"], "--lambda-mask"), (["--k", "3"], "--k"),
                                          (["--masking", "none"], "--masking"), (["--no-tgnn"], "--no-tgnn"),
                                          (["--depth", "2"], "--depth"), (["--mask-budget", "1"], "--mask-budget")])
def test_train_refuses_the_other_predictors_flags_by_name(data_dir: Path, flags: list[str], named: str,
                                                          capsys: pytest.CaptureFixture) -> None:
    assert main(["train", "--data", str(data_dir), "--predictor", "mlp", *flags, "--device", "cpu"]) == 2
    assert f"{named} do not apply to --predictor mlp" in capsys.readouterr().err


def test_mlp_layers_is_mlp_only(data_dir: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["train", "--data", str(data_dir), "--predictor", "wag", "--mlp-layers", "2", "--device", "cpu"]) == 2
    assert "--mlp-layers do not apply to --predictor wag" in capsys.readouterr().err


def test_train_cli_writes_an_mlp_checkpoint_with_its_flags(data_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "mlp"
    assert main(["train", "--data", str(data_dir), "--predictor", "mlp", "--out", str(out), "--epochs", "1",
                 "--batch-size", "32", "--mlp-width", "48", "--mlp-layers", "2", "--pred-len", "2",
                 "--no-progress", "--device", "cpu"]) == 0
    config = load_predictor(out / "best.pt").predictor.config
    assert (config.width, config.hidden_layers, config.pred_len, config.history_len) == (48, 2, 2, 1)


def test_an_mlp_run_resumes_exactly(data_dir: Path, tmp_path: Path) -> None:
    def options(out: Path, epochs: int, resume: bool = False) -> TrainOptions:
        return TrainOptions(data_dir=data_dir, out_dir=out, model=MlpConfig(width=32, hidden_layers=2, pred_len=2),
                            train=TrainConfig(epochs=epochs, batch_size=32, lr_predictor=1e-3), device="cpu",
                            resume=resume, progress=False)

    straight = train(options(tmp_path / "straight", 2))
    train(options(tmp_path / "split", 1))
    resumed = train(options(tmp_path / "split", 2, resume=True))
    assert [row["val_loss"] for row in resumed.history] == [row["val_loss"] for row in straight.history]
    # The rollout loss is the training loss: nothing masked, nothing random.
    assert all(row["val_rollout"] == row["val_futu"] == row["val_loss"] for row in straight.history)
