"""`wag-plan evaluate --ensemble`: several predictors, one latent cost (their mean)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from wag_plan.atomic_io import save_torch_atomic
from wag_plan.cli import main
from wag_plan.evaluation.agents.latent import LatentPlanningAgent
from wag_plan.evaluation.config import ProtocolConfig
from wag_plan.evaluation.world_model.costs import LatentCost
from wag_plan.evaluation.world_model.ensemble import EnsembleModel, load_ensemble
from wag_plan.evaluation.world_model.latent_model import EncoderPredictorModel, load_latent_model
from wag_plan.evaluation.protocol import LatentState
from wag_plan.evaluation.options import EvaluateOptions
from helpers_eval import write_tiny_checkpoint

FAST = ["--episodes", "3", "--samples", "8", "--elites", "2", "--iterations", "2", "--device", "cpu",
        "--threads", "1", "--no-progress"]
CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def checkpoint(dataset, tmp_path_factory):
    return write_tiny_checkpoint(tmp_path_factory.mktemp("ckpt"), dataset, models=("wag", "cjepa"), seed=0)


@pytest.fixture(scope="module")
def other_predictor(dataset, tmp_path_factory) -> Path:
    """A second untrained WaG with other weights (seed 1), on the same encoder's slots."""
    return write_tiny_checkpoint(tmp_path_factory.mktemp("ckpt1"), dataset, models=("wag",), seed=1) / "wag.pt"


def _problem(seed: int = 0) -> tuple[LatentState, torch.Tensor, LatentState, torch.Tensor]:
    """A history (2, 3, 4, 128), its actions, a goal and candidates (2, 6, 5, 10)."""
    g = torch.Generator().manual_seed(seed)
    history = LatentState(torch.randn(2, 3, 4, 128, generator=g), torch.randn(2, 3, 4, generator=g))
    goal = LatentState(torch.randn(2, 4, 128, generator=g), torch.randn(2, 4, generator=g))
    return history, torch.randn(2, 2, 10, generator=g), goal, torch.randn(2, 6, 5, 10, generator=g)


def _costs(model, cost: LatentCost = LatentCost()) -> torch.Tensor:
    agent = LatentPlanningAgent(model, None, cost, ProtocolConfig(), proposal=lambda *a: None)
    history, actions, goal, candidates = _problem()
    with torch.no_grad():
        return agent.cost_fn(history, actions, goal)(candidates)


def test_the_cost_is_the_mean_of_the_members_costs(checkpoint, other_predictor, one_torch_thread):
    first = load_latent_model(checkpoint, "wag", CPU)
    theirs = load_latent_model(other_predictor.parent, "wag", CPU)
    second = EncoderPredictorModel(first.encoder, theirs.predictor, theirs.stats, CPU)
    alone_first, alone_second = _costs(first), _costs(second)
    assert not torch.allclose(alone_first, alone_second)  # the two predictors do differ
    ensemble = load_ensemble(first, [other_predictor], "wag", CPU)
    assert len(ensemble) == 2 and not any(m.convert for m in ensemble.members)  # same statistics
    torch.testing.assert_close(_costs(ensemble), (alone_first + alone_second) / 2)
    # ... also when scored at the best step, and an ensemble of a model with itself is that model.
    best = LatentCost(dataclasses.replace(LatentCost().config, cost_over="min"))
    torch.testing.assert_close(_costs(ensemble, best), (_costs(first, best) + _costs(second, best)) / 2)
    torch.testing.assert_close(_costs(load_ensemble(first, [checkpoint / "wag.pt"], "wag", CPU)), alone_first,
                               rtol=0, atol=0)
    # `rollout` (videos) is the members' mean prediction.
    history, actions, _, candidates = _problem()
    history, actions = LatentState(history.slots[:1], history.proprio[:1]), actions[:1]  # shared by 6 candidates
    with torch.no_grad():
        mean = ensemble.rollout(history, actions, candidates[0])
        a, b = first.rollout(history, actions, candidates[0]), second.rollout(history, actions, candidates[0])
    torch.testing.assert_close(mean.slots, (a.slots + b.slots) / 2)


def test_a_member_with_other_statistics_sees_its_own_latent_space(checkpoint, other_predictor):
    first = load_latent_model(checkpoint, "wag", CPU)
    theirs = load_latent_model(other_predictor.parent, "wag", CPU)
    stats = dataclasses.replace(first.stats, slot_mean=tuple(np.linspace(-1, 1, 4 * 128)), slot_std=2.5,
                                proprio_mean=(10.0, -5.0, 1.0, 0.0), action_std=tuple(2 * s for s in first.stats.action_std))
    other = EncoderPredictorModel(first.encoder, theirs.predictor, stats, CPU)
    member = EnsembleModel([first, other]).members[1]
    assert member.convert
    g = torch.Generator().manual_seed(3)
    raw_slots, raw_proprio = torch.randn(2, 3, 4, 128, generator=g), 100 * torch.randn(2, 3, 4, generator=g)
    raw_actions = torch.randn(2, 5, 10, generator=g)
    ours = LatentState(first.stats.normalize_slots(raw_slots), first.stats.normalize_proprio(raw_proprio))
    converted, (actions,) = member._to_member(ours, [first.stats.normalize_actions(raw_actions)])
    torch.testing.assert_close(converted.slots, stats.normalize_slots(raw_slots))
    torch.testing.assert_close(converted.proprio, stats.normalize_proprio(raw_proprio))
    torch.testing.assert_close(actions, stats.normalize_actions(raw_actions))
    back = member._from_member(converted)
    torch.testing.assert_close(back.slots, ours.slots, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(back.proprio, ours.proprio, rtol=1e-5, atol=1e-4)


def test_bad_members_are_refused(checkpoint, other_predictor, tmp_path):
    first = load_latent_model(checkpoint, "wag", CPU)
    with pytest.raises(FileNotFoundError, match="not found"):
        load_ensemble(first, [tmp_path / "missing.pt"], "wag", CPU)
    with pytest.raises(ValueError, match="holds a 'cjepa' predictor"):
        load_ensemble(first, [checkpoint / "cjepa.pt"], "wag", CPU)
    foreign = torch.load(other_predictor, weights_only=True)
    foreign["encoder_hash"] = "0123456789abcdef"
    save_torch_atomic(tmp_path / "foreign.pt", foreign)
    with pytest.raises(ValueError, match="slots of encoder 0123456789abcdef"):
        load_ensemble(first, [tmp_path / "foreign.pt"], "wag", CPU)
    with pytest.raises(ValueError, match="at least 2"):
        EnsembleModel([first])
    for model, planner in (("oracle", "cem"), ("wag", "noop"), ("wag", "random")):
        with pytest.raises(ValueError, match="drop --ensemble"):
            EvaluateOptions(model=model, planner=planner, ensemble=(other_predictor,))


def test_evaluate_with_an_ensemble_records_it(checkpoint, other_predictor, tmp_path, capsys):
    out = tmp_path / "ens"
    assert main(["evaluate", "--seeds", "0", "--checkpoint", str(checkpoint), "--out", str(out),
                 "--ensemble", str(other_predictor), *FAST]) == 0
    result = json.loads((out / "results.json").read_text())
    assert result["ensemble"]["predictors"] == ["wag.pt", str(other_predictor)]
    assert result["seeds"][0]["episodes"] == 3
    # The same directory without the ensemble is another configuration, not a resume.
    assert main(["evaluate", "--seeds", "0", "--checkpoint", str(checkpoint), "--out", str(out), *FAST]) == 2
    assert "another configuration" in capsys.readouterr().err
    plain = tmp_path / "plain"
    assert main(["evaluate", "--seeds", "0", "--checkpoint", str(checkpoint), "--out", str(plain), *FAST]) == 0
    assert "ensemble" not in json.loads((plain / "results.json").read_text())  # old fingerprints unchanged
    assert main(["evaluate", "--seeds", "0", "--checkpoint", str(checkpoint), "--planner", "policy",
                 "--ensemble", str(other_predictor), *FAST]) == 2
    assert "scores none" in capsys.readouterr().err
