"""DAgger for the proposal policy: `wag-plan lab label-proposal` and `train-proposal --labels`."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from test_proposal import write_proposal_checkpoint
from test_train_data import FAKE_HASH, make_fake_dataset
from wag_plan.cli import main
from wag_plan.model.normalization import NormStats
from wag_plan.proposal import ProposalConfig, ProposalPolicy, load_proposal
from wag_plan.proposal.teacher_labels import LABELS_CONFIG, LABELS_KIND, TeacherLabels, labels_path, load_label_dirs
from wag_plan.proposal.training import ProposalTrainConfig, train_proposal

TINY = ProposalConfig(width=32, hidden_layers=1)
pytestmark = pytest.mark.usefixtures("one_torch_thread")


# --- labelling ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny checkpoint with an untrained proposal, and a bundle of its dataset's train split."""
    from wag_plan.evaluation.episodes import export_bundle

    root, data = write_proposal_checkpoint(tmp_path_factory, train_episodes=2)
    export_bundle(data, root / "train_episodes.npz", split="train")
    return root


BUDGET = ["--samples", "6", "--elites", "2", "--iterations", "2"]
COMMON = ["--seeds", "0", "--episodes", "3", "--device", "cpu", "--threads", "1", "--workers", "1", "--no-progress"]


def _label(checkpoint: Path, out: Path, *extra: str) -> int:
    return main(["lab", "label-proposal", "--checkpoint", str(checkpoint), "--episodes-file",
                 str(checkpoint / "train_episodes.npz"), "--out", str(out), *BUDGET, *COMMON, *extra])


def _evaluate(checkpoint: Path, out: Path, *extra: str) -> dict:
    assert main(["evaluate", "--checkpoint", str(checkpoint), "--episodes-file", str(checkpoint / "train_episodes.npz"),
                 "--execute-blocks", "1", "--out", str(out), *COMMON, *extra]) == 0
    return json.loads((out / "results.json").read_text())


def test_labels_follow_the_policys_own_episodes_and_hold_the_teachers_first_block(checkpoint: Path,
                                                                                   tmp_path: Path) -> None:
    assert _label(checkpoint, tmp_path / "learner") == 0
    saved = json.loads((tmp_path / "learner" / LABELS_CONFIG).read_text())
    labels = TeacherLabels.load(labels_path(tmp_path / "learner", 0))
    # beta 0 executes the policy exactly as `evaluate --planner policy --execute-blocks 1` does.
    policy_run = _evaluate(checkpoint, tmp_path / "policy", "--planner", "policy")
    assert saved["seeds"]["0"]["successes"] == policy_run["seeds"][0]["successes"]
    assert len(labels) == policy_run["seeds"][0]["episode_plans"] > 3
    assert labels.actions.shape[1:] == (1, 10) and labels.slots.shape[1:] == (4, 128)
    assert set(labels.blocks_to_goal.tolist()) <= {1, 2, 3, 4, 5} and labels.blocks_to_goal[0] == 5
    assert saved["setting"]["kind"] == LABELS_KIND and saved["setting"]["teacher"]["model"] == "oracle"
    # beta 1 executes the teacher: the oracle from the policy, replanned every block, scored at its best step.
    assert _label(checkpoint, tmp_path / "teacher", "--beta", "1") == 0
    teacher = json.loads((tmp_path / "teacher" / LABELS_CONFIG).read_text())
    oracle_run = _evaluate(checkpoint, tmp_path / "oracle", "--model", "oracle", "--planner", "cem-policy",
                           "--cost-over", "min", *BUDGET)
    assert teacher["seeds"]["0"]["successes"] == oracle_run["seeds"][0]["successes"]
    # Deterministic, and what the teacher chose is what was labelled.
    assert _label(checkpoint, tmp_path / "teacher2", "--beta", "1") == 0
    again = TeacherLabels.load(labels_path(tmp_path / "teacher2", 0))
    first = TeacherLabels.load(labels_path(tmp_path / "teacher", 0))
    np.testing.assert_array_equal(first.actions, again.actions)


def test_labelling_resumes_refuses_other_settings_and_val_problems(checkpoint: Path, tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "labels"
    assert _label(checkpoint, out) == 0
    before = labels_path(out, 0).stat().st_mtime_ns
    assert _label(checkpoint, out) == 0
    assert "resumed" in capsys.readouterr().out and labels_path(out, 0).stat().st_mtime_ns == before
    assert _label(checkpoint, out, "--beta", "0.5") == 2
    assert "other settings" in capsys.readouterr().err
    assert main(["lab", "label-proposal", "--checkpoint", str(checkpoint), "--episodes-file",
                 str(checkpoint / "episodes.npz"), "--out", str(tmp_path / "val"), *BUDGET, *COMMON]) == 2
    assert "val-split problems" in capsys.readouterr().err


def test_the_policy_plans_from_observations_only(checkpoint: Path, tmp_path: Path, monkeypatch) -> None:
    from wag_plan.evaluation.agents.latent import LatentPlanningAgent
    from wag_plan.evaluation.protocol import PrivilegedPlanRequest

    seen = []
    original = LatentPlanningAgent.encode_request

    def spy(self, request):
        seen.append(type(request))
        return original(self, request)

    monkeypatch.setattr(LatentPlanningAgent, "encode_request", spy)
    assert _label(checkpoint, tmp_path / "spy") == 0
    assert seen and PrivilegedPlanRequest not in seen


# --- training on labels --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_fake_dataset(tmp_path_factory.mktemp("fake") / "data")


def _dataset_stats(data_dir: Path) -> NormStats:
    from wag_plan.training.data import open_slot_cache, read_dataset_meta

    slots = open_slot_cache(data_dir, FAKE_HASH, TINY.n_slots, TINY.slot_dim)
    return NormStats.from_dataset_meta(read_dataset_meta(data_dir), TINY.frameskip).with_slot_statistics(slots["train"])


def _write_labels(out: Path, stats: NormStats, encoder_hash: str = FAKE_HASH, n: int = 64) -> TeacherLabels:
    """Random states whose teacher always answers +2 in every action dimension."""
    rng = np.random.default_rng(0)
    labels = TeacherLabels(slots=rng.normal(size=(n, 4, 128)).astype(np.float32),
                           proprio=rng.normal(size=(n, 4)).astype(np.float32),
                           goal_slots=rng.normal(size=(n, 4, 128)).astype(np.float32),
                           goal_proprio=rng.normal(size=(n, 4)).astype(np.float32),
                           blocks_to_goal=rng.integers(1, 6, n).astype(np.int64),
                           actions=np.full((n, 1, 10), 2.0, dtype=np.float32))
    out.mkdir(parents=True)
    labels.save(labels_path(out, 7))
    (out / LABELS_CONFIG).write_text(json.dumps({"setting": {"kind": LABELS_KIND, "encoder_hash": encoder_hash,
                                                             "norm_stats": stats.to_dict()},
                                                 "seeds": {"7": {"labels": n}}}))
    return labels


def _fit(policy: ProposalPolicy, labels: TeacherLabels) -> float:
    """Mean squared error of the policy's first block against the labels."""
    with torch.no_grad():
        out = policy(torch.as_tensor(labels.slots), torch.as_tensor(labels.proprio), torch.as_tensor(labels.goal_slots),
                     torch.as_tensor(labels.goal_proprio))
    return float((out[:, :1] - torch.as_tensor(labels.actions)).square().mean())


def test_labels_pull_the_policy_towards_the_teacher_and_init_from_starts_from_weights(data_dir: Path,
                                                                                      tmp_path: Path) -> None:
    stats = _dataset_stats(data_dir)
    labels = _write_labels(tmp_path / "labels", stats)
    cfg = ProposalTrainConfig(epochs=2, batch_size=32, lr=3e-3, labels_repeat=8)
    plain = train_proposal(data_dir, tmp_path / "plain", cfg, TINY, progress=False)
    taught = train_proposal(data_dir, tmp_path / "taught", cfg, TINY, progress=False, labels=(tmp_path / "labels",))
    assert taught["teacher_labels"] == len(labels) and "teacher_labels" not in plain
    fit_plain = _fit(load_proposal(tmp_path / "plain" / "last.pt").policy, labels)
    fit_taught = _fit(load_proposal(tmp_path / "taught" / "last.pt").policy, labels)
    assert fit_taught < 0.5 * fit_plain
    again = train_proposal(data_dir, tmp_path / "taught2", cfg, TINY, progress=False, labels=(tmp_path / "labels",))
    assert [r["val_loss"] for r in again["history"]] == [r["val_loss"] for r in taught["history"]]
    # A resume must train on the same labels.
    with pytest.raises(ValueError, match="different config"):
        train_proposal(data_dir, tmp_path / "taught", ProposalTrainConfig(epochs=3, batch_size=32, lr=3e-3,
                                                                          labels_repeat=8), TINY, resume=True,
                       progress=False)
    # --init-from: a run with a vanishing learning rate stays where the given weights were.
    still = ProposalTrainConfig(epochs=1, batch_size=32, lr=1e-12)
    started = train_proposal(data_dir, tmp_path / "init", still, TINY, progress=False,
                             init_from=tmp_path / "taught" / "last.pt")
    assert started["history"][0]["val_loss"] == pytest.approx(taught["history"][-1]["val_loss"], rel=1e-4)
    assert started["init_from"] == str(tmp_path / "taught" / "last.pt")
    with pytest.raises(ValueError, match="different config"):
        train_proposal(data_dir, tmp_path / "wide", still, ProposalConfig(width=64, hidden_layers=1), progress=False,
                       init_from=tmp_path / "taught" / "last.pt")


def test_labels_of_another_encoder_or_dataset_are_refused(data_dir: Path, tmp_path: Path) -> None:
    stats = _dataset_stats(data_dir)
    _write_labels(tmp_path / "foreign", stats, encoder_hash="anotherencoder")
    with pytest.raises(ValueError, match="encoder anotherencoder"):
        load_label_dirs((tmp_path / "foreign",), FAKE_HASH, stats)
    shifted = NormStats.from_dict({**stats.to_dict(), "slot_std": stats.slot_std * 2})
    _write_labels(tmp_path / "shifted", shifted)
    with pytest.raises(ValueError, match="other statistics"):
        load_label_dirs((tmp_path / "shifted",), FAKE_HASH, stats)
    with pytest.raises(FileNotFoundError, match="label-proposal"):
        load_label_dirs((tmp_path / "nothing",), FAKE_HASH, stats)
    shutil.rmtree(tmp_path / "shifted")


def test_label_fit_scores_policies_and_a_second_teacher_on_the_same_states(checkpoint: Path, tmp_path: Path,
                                                                           capsys: pytest.CaptureFixture) -> None:
    from wag_plan.lab.dagger import first_block_errors, policy_first_blocks

    assert _label(checkpoint, tmp_path / "a") == 0
    # Another teacher budget, the same executed policy: the same states, other labels.
    assert main(["lab", "label-proposal", "--checkpoint", str(checkpoint), "--episodes-file",
                 str(checkpoint / "train_episodes.npz"), "--out", str(tmp_path / "b"), "--samples", "4", "--elites",
                 "2", "--iterations", "1", *COMMON]) == 0
    capsys.readouterr()
    a, b = (TeacherLabels.load(labels_path(tmp_path / d, 0)) for d in "ab")
    assert main(["lab", "label-fit", "--labels", str(tmp_path / "a"), "--same-states", str(tmp_path / "b"), "--policy",
                 str(checkpoint / "proposal.pt")]) == 0
    out = capsys.readouterr().out
    teachers = first_block_errors(b.actions[:, 0], a)
    assert teachers.mean() > 0 and f"first-block MSE {teachers.mean():.4f}" in out
    policy = first_block_errors(policy_first_blocks(load_proposal(checkpoint / "proposal.pt").policy, a), a)
    assert f"proposal.pt: first-block MSE {policy.mean():.4f}" in out
    assert main(["lab", "label-fit", "--labels", str(tmp_path / "a")]) == 2
    assert "nothing to compare" in capsys.readouterr().err
    assert main(["lab", "label-fit", "--labels", str(tmp_path / "a"), "--seeds", "5", "--policy",
                 str(checkpoint / "proposal.pt")]) == 2
    assert "not [5]" in capsys.readouterr().err
    # With the teacher executing, later states are other states: refused, not compared row by row.
    assert _label(checkpoint, tmp_path / "c", "--beta", "1") == 0
    assert main(["lab", "label-fit", "--labels", str(tmp_path / "a"), "--same-states", str(tmp_path / "c")]) == 2
    assert "did not label the same states" in capsys.readouterr().err
