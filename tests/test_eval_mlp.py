"""`wag-plan evaluate --model mlp` on a tiny checkpoint (state encoder + untrained MLP): it plans,
records the model and the state cost's slot scale, and refuses an mlp.pt of another token layout."""

from __future__ import annotations

import json
import math
import shutil

import pytest

from helpers_eval import write_tiny_checkpoint
from wag_plan.atomic_io import save_torch_atomic
from wag_plan.cli import main
from wag_plan.model import MlpConfig, NormStats, build_predictor, checkpoint_dict, load_predictor

FAST = ["--episodes", "3", "--samples", "8", "--elites", "2", "--iterations", "2", "--device", "cpu",
        "--threads", "1", "--no-progress"]


@pytest.fixture(scope="module")
def checkpoint(dataset, tmp_path_factory):
    return write_tiny_checkpoint(tmp_path_factory.mktemp("ckpt"), dataset, models=("mlp",))


def test_evaluate_model_mlp_plans_on_state_tokens(checkpoint, tmp_path, capsys):
    out = tmp_path / "res"
    assert main(["evaluate", "--seeds", "0", "--model", "mlp", "--checkpoint", str(checkpoint),
                 "--out", str(out), *FAST]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["model"] == "mlp" and results["episodes"] == 3 and len(results["records"]) == 3
    assert results["observation"] == "state (upper-bound ablation)" and results["encoder_kind"] == "state_encoder"
    # State tokens are a pose metric: the slot term is read as the squared pose error.
    assert results["cost"]["slot_scale"] > 0
    assert "model=mlp planner=cem" in capsys.readouterr().out


def test_evaluate_model_mlp_without_mlp_pt_names_the_file(dataset, tmp_path, capsys):
    only_wag = write_tiny_checkpoint(tmp_path / "ckpt", dataset, models=("wag",))
    assert main(["evaluate", "--seeds", "0", "--model", "mlp", "--checkpoint", str(only_wag),
                 "--out", str(tmp_path / "r"), *FAST]) == 2
    assert "mlp.pt" in capsys.readouterr().err


def test_an_mlp_of_another_token_layout_is_refused_by_evaluate(checkpoint, tmp_path, capsys):
    broken = tmp_path / "broken"
    shutil.copytree(checkpoint, broken)
    saved = load_predictor(checkpoint / "mlp.pt")
    stats = NormStats.from_dict({**saved.stats.to_dict(), "slot_mean": [0.0] * (4 * 64)})
    save_torch_atomic(broken / "mlp.pt", checkpoint_dict(build_predictor(MlpConfig(slot_dim=64, width=32)), stats,
                                                         saved.encoder_hash, epoch=0, val_loss=math.nan))
    assert main(["evaluate", "--seeds", "0", "--model", "mlp", "--checkpoint", str(broken),
                 "--out", str(tmp_path / "r"), *FAST]) == 2
    assert "trained on tokens of 4 slots x 64, but these are 4 x 128" in capsys.readouterr().err


def test_the_pose_cost_is_refused_for_the_mlp():
    from wag_plan.evaluation import EvaluateOptions
    from wag_plan.evaluation.config import LatentCostConfig

    with pytest.raises(ValueError, match="not fitted for --model mlp"):
        EvaluateOptions(model="mlp", cost=LatentCostConfig(space="pose"))


def test_check_exploitation_probes_the_mlp(checkpoint, tmp_path, capsys):
    out = tmp_path / "exploit.json"
    assert main(["lab", "check-exploitation", "--model", "mlp", "--checkpoint", str(checkpoint), "--seed", "0",
                 "--episodes", "3", "--samples", "8", "--elites", "2", "--iterations", "2", "--rank-candidates", "4",
                 "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["episodes"] >= 1 and "summary: seed 0" in capsys.readouterr().out
    with pytest.raises(SystemExit):  # the simulator has no model errors to probe
        main(["lab", "check-exploitation", "--model", "oracle", "--checkpoint", str(checkpoint)])
