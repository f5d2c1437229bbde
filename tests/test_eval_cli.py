"""`wag-plan evaluate` end to end on a tiny checkpoint: results, resume, videos, bad input."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from wag_plan.cli import main
from wag_plan.evaluation.report.video import PANEL, strip_steps
from helpers_eval import write_tiny_checkpoint

FAST = ["--episodes", "3", "--samples", "8", "--elites", "2", "--iterations", "2", "--device", "cpu",
        "--threads", "1", "--no-progress"]


@pytest.fixture(scope="module")
def checkpoint(dataset, tmp_path_factory):
    """State encoder + an UNTRAINED tiny WaG predictor + the episode bundle."""
    return write_tiny_checkpoint(tmp_path_factory.mktemp("ckpt"), dataset, models=("wag",))


def test_evaluate_end_to_end_and_resume(checkpoint, tmp_path, capsys):
    out = tmp_path / "res"
    assert main(["evaluate", "--seeds", "0", "--checkpoint", str(checkpoint), "--out", str(out),
                 "--video", str(tmp_path / "vid"), "--video-episodes", "1", *FAST]) == 0
    first = json.loads((out / "results.json").read_text())
    for key in ("mean_success_rate", "std_success_rate", "wall_time_s", "seconds_per_plan", "goal_distance_px"):
        assert key in first
    assert first["seeds"][0]["seed"] == 0 and first["seeds"][0]["episodes"] == 3
    assert len(first["records"]) == 3 and {"start_state", "goal_state", "success_step",
                                           "final_pos_error_px"} <= set(first["records"][0])
    assert first["model"] == "wag" and first["planner_budget"] == "8/2/2"
    assert "success rate" in capsys.readouterr().out
    # The search's cost per iteration, per plan of the episode (2 iterations in FAST).
    trace = first["seeds"][0]["cost_over_iterations"]
    assert set(trace) <= {"0", "1"} and "0" in trace
    assert len(trace["0"]["best"]) == 2 and all(np.isfinite(trace["0"]["elite_mean"]))
    assert trace["0"]["best"][-1] <= trace["0"]["elite_mean"][-1]
    png = tmp_path / "costs.png"
    assert main(["lab", "plot-costs", str(out / "results.json"), "--out", str(png)]) == 0
    assert cv2.imread(str(png)) is not None and "cost curves" in capsys.readouterr().out

    # The video: observed | decoded-prediction panels only with a decoder; the state encoder has none.
    videos = sorted((tmp_path / "vid").glob("*.mp4"))
    assert len(videos) == 1
    cap = cv2.VideoCapture(str(videos[0]))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == first["records"][0]["steps"] + 1
    cap.release()
    # Beside it the frame strip: one row (no decoder), one column per shown step, distinct frames.
    strip = cv2.imread(str(videos[0].with_suffix(".png")))
    steps = strip_steps(first["records"][0]["steps"] + 1)
    assert strip.shape == (PANEL, len(steps) * PANEL, 3) and len(steps) == min(8, first["records"][0]["steps"] + 1)
    columns = [strip[:, k * PANEL:(k + 1) * PANEL] for k in range(len(steps))]
    assert all(not np.array_equal(a, b) for a, b in zip(columns, columns[1:]))

    # Resume: seed 0 is reused, seed 1 computed; results.json covers both.
    assert main(["evaluate", "--seeds", "0", "1", "--checkpoint", str(checkpoint), "--out", str(out), *FAST]) == 0
    assert "seed 0: resumed" in capsys.readouterr().out
    both = json.loads((out / "results.json").read_text())
    assert [s["seed"] for s in both["seeds"]] == [0, 1]
    assert both["records"][:3] == first["records"]
    assert not list(out.rglob("*.tmp"))  # atomic writes leave no temp files

    # Another configuration in the same directory is refused, not mixed.
    assert main(["evaluate", "--seeds", "0", "--checkpoint", str(checkpoint), "--out", str(out),
                 "--proprio-weight", "0.5", *FAST]) == 2
    assert "another configuration" in capsys.readouterr().err
    # Uniform slot weights are recorded as nothing (runs from before the flag keep resuming); others count.
    assert "slot_weights" not in first["cost"]
    assert main(["evaluate", "--seeds", "0", "--checkpoint", str(checkpoint), "--out", str(out),
                 "--slot-weights", "0", "0", "1", "1", *FAST]) == 2
    assert "another configuration" in capsys.readouterr().err


def test_lower_bounds_need_no_model(checkpoint, tmp_path):
    only_episodes = tmp_path / "ck"
    only_episodes.mkdir()
    shutil.copy(checkpoint / "episodes.npz", only_episodes / "episodes.npz")
    for planner in ("noop", "random"):
        assert main(["evaluate", "--seeds", "0", "--checkpoint", str(only_episodes), "--planner", planner,
                     "--out", str(tmp_path / planner), *FAST]) == 0
        res = json.loads((tmp_path / planner / "results.json").read_text())
        assert res["model"] == "none" and res["episodes"] == 3


def test_bad_input_gives_clear_errors(checkpoint, tmp_path, capsys):
    def run(ck, *extra):
        code = main(["evaluate", "--seeds", "0", "--checkpoint", str(ck), "--out", str(tmp_path / "r"),
                     "--no-resume", *FAST, *extra])
        return code, capsys.readouterr().err

    code, err = run(tmp_path / "nowhere")
    assert code == 2 and "not found" in err

    broken = tmp_path / "broken"
    shutil.copytree(checkpoint, broken)
    (broken / "wag.pt").unlink()
    code, err = run(broken)
    assert code == 2 and "wag.pt" in err and "missing" in err

    (broken / "wag.pt").write_bytes((checkpoint / "wag.pt").read_bytes()[:500])  # partial file
    code, err = run(broken)
    assert code == 2 and "cannot read" in err

    from wag_plan.atomic_io import save_torch_atomic
    from wag_plan.encoders import StateEncoder, StateEncoderConfig

    shutil.copy(checkpoint / "wag.pt", broken / "wag.pt")
    save_torch_atomic(broken / "encoder.pt", StateEncoder(StateEncoderConfig(embedding_seed=1)).checkpoint())
    code, err = run(broken)
    assert code == 2 and "mismatched" in err

    code, err = run(checkpoint, "--model", "cjepa")
    assert code == 2 and "cjepa.pt" in err

    code, err = run(checkpoint, "--episodes", "100000")
    assert code == 2 and "start rows" in err

    code, err = run(checkpoint, "--slot-weights", "1", "1", "1")
    assert code == 2 and "3 weights but the model has 4 slots" in err

    code, err = run(checkpoint, "--threads", "0")
    assert code == 2 and "threads must be >= 1" in err
    code, err = run(checkpoint, "--elites", "0")  # refused, not replaced by the default
    assert code == 2 and "planner budget must be positive" in err and "num_elites=0" in err

    with pytest.raises(SystemExit):
        main(["evaluate", "--planner", "gradient"])


def test_video_with_a_decoder_shows_the_prediction_panel(dataset, checkpoint, tmp_path):
    """An UNTRAINED slot autoencoder (it has a decoder) + a tiny predictor on its hash."""
    import math

    from wag_plan.atomic_io import save_torch_atomic
    from wag_plan.encoders import SlotAutoencoder, SlotEncoderConfig
    from wag_plan.model import NormStats, WagConfig, build_predictor, checkpoint_dict

    ck = tmp_path / "slot"
    ck.mkdir()
    encoder = SlotAutoencoder(SlotEncoderConfig())
    save_torch_atomic(ck / "encoder.pt", encoder.checkpoint())
    stats = NormStats.from_dataset_meta(json.loads((dataset / "meta.json").read_text()), frameskip=5)
    predictor = build_predictor(WagConfig(mlp_width=32, proprio_head_width=16))
    save_torch_atomic(ck / "wag.pt", checkpoint_dict(predictor, stats, encoder.encoder_hash(), 0, math.nan))
    shutil.copy(checkpoint / "episodes.npz", ck / "episodes.npz")
    assert main(["evaluate", "--seeds", "0", "--checkpoint", str(ck), "--out", str(tmp_path / "r"),
                 "--video", str(tmp_path / "v"), "--video-episodes", "1", *FAST, "--episodes", "1",
                 "--samples", "4", "--iterations", "1"]) == 0
    res = json.loads((tmp_path / "r" / "results.json").read_text())
    assert res["observation"] == "pixels"
    (video,) = (tmp_path / "v").glob("*.mp4")
    cap = cv2.VideoCapture(str(video))
    assert cap.get(cv2.CAP_PROP_FRAME_WIDTH) == 2 * cap.get(cv2.CAP_PROP_FRAME_HEIGHT)  # observed | predicted
    cap.release()
    strip = cv2.imread(str(video.with_suffix(".png")))  # observed over imagined, one column per shown step
    n_frames = res["records"][0]["steps"] + 1
    assert strip.shape == (2 * PANEL, len(strip_steps(n_frames)) * PANEL, 3)
    assert not np.array_equal(strip[:PANEL], strip[PANEL:])


def test_check_exploitation_scores_the_chosen_and_the_recorded_actions(dataset, checkpoint, tmp_path, capsys):
    from envs import PushTEnv
    from envs.geometry import goal_errors
    from wag_plan.evaluation.episodes import build_episodes, load_bundle, observation_state
    from wag_plan.lab.exploitation import recorded_relative_actions

    # The recorded actions it scores are the ones that lead from each start to its goal.
    bundle = load_bundle(checkpoint / "episodes.npz")
    episodes = build_episodes(bundle, 0, 3, 25)
    actions = recorded_relative_actions(bundle, episodes, 25)
    env = PushTEnv(obs_type="state", action_mode="relative", render_size=bundle.render_size)
    for episode, sequence in zip(episodes, actions):
        env.reset(options={"sim_state": episode.start_sim})
        for action in sequence:
            env.step(action)
        pos, ang = goal_errors(observation_state(env.get_state()), episode.goal_state)
        assert pos < 2.0 and ang < 0.02

    out = tmp_path / "exploit.json"
    assert main(["lab", "check-exploitation", "--checkpoint", str(checkpoint), "--seed", "0", "--episodes", "3",
                 "--samples", "8", "--elites", "2", "--iterations", "2", "--rank-candidates", "4",
                 "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert "summary: seed 0" in capsys.readouterr().out
    rows = result["records"]
    assert 1 <= result["episodes"] == len(rows) <= 3  # episodes solved at step 0 have no plan
    for row in rows:
        assert all(np.isfinite(row[k]) for k in ("cost_plan", "cost_recorded", "cost_zero"))
    # The summary is the records' aggregate, not a figure computed apart from them.
    assert result["plan_beats_recorded"] == pytest.approx(np.mean([r["cost_plan"] < r["cost_recorded"] for r in rows]))
    assert result["success_rate"] == pytest.approx(np.mean([r["success"] for r in rows]))
    for key in ("plan", "recorded", "zero"):
        assert result["mean_cost"][key] == pytest.approx(np.mean([r[f"cost_{key}"] for r in rows]))
    ranking = result["ranking"]
    assert ranking["candidates"] == 4
    for key in ("spearman", "encoder_spearman", "true_cost_best", "true_cost_plan"):
        assert ranking[key] == pytest.approx(np.nanmean([r[key] for r in rows]))


def test_spearman_is_the_rank_correlation():
    from wag_plan.encoders.ruler import spearman

    a = np.array([0.3, 1.7, -2.0, 5.0, 0.9])
    assert spearman(a, a ** 3) == pytest.approx(1.0)  # monotone: ranks agree
    assert spearman(a, -np.exp(a)) == pytest.approx(-1.0)
    # ranks (1, 3, 0, 4, 2) against (0, 1, 2, 3, 4): sum(d^2) = 1 + 4 + 4 + 1 + 4 = 14, so 1 - 6 * 14 / (5 * 24) = 0.3
    assert spearman(a, np.arange(5.0)) == pytest.approx(0.3)


class _RecordedActionsAgent:
    """Plans exactly the recorded actions of each episode; otherwise the wrapped latent agent."""

    def __init__(self, agent, recorded: np.ndarray) -> None:
        self._agent, self._recorded = agent, recorded

    def __getattr__(self, name):
        return getattr(self._agent, name)

    def plan(self, request, plan_index: int) -> np.ndarray:
        return self._recorded[[int(i) for i in request.problem_ids]]


def test_exploitation_probe_scores_the_chosen_plan_and_executes_it_in_the_ranking(checkpoint):
    """With the recorded actions as the plan, 'plan' and 'recorded' cost the same in the model, and the
    ranking's candidate 0 (the plan, denormalised and executed in its own simulator) reaches the goal:
    a mix-up of normalisation, episode order or candidate layout would fail here."""
    from wag_plan.evaluation.config import ProtocolConfig
    from wag_plan.evaluation.episodes import build_episodes, load_bundle
    from wag_plan.lab.exploitation import CandidateRanking, ExploitationProbe, recorded_relative_actions
    from wag_plan.evaluation.loop import run_seed
    from wag_plan.evaluation.agents.build import build_agent
    from wag_plan.evaluation.options import EvaluateOptions

    protocol = ProtocolConfig(episodes_per_seed=3)
    bundle = load_bundle(checkpoint / "episodes.npz")
    agent, _, _ = build_agent(EvaluateOptions(seeds=(0,), checkpoint=checkpoint, protocol=protocol), bundle)
    episodes = build_episodes(bundle, 0, 3, protocol.goal_offset)
    recorded = recorded_relative_actions(bundle, episodes, protocol.steps_per_plan)
    ranking = CandidateRanking(episodes, bundle.render_size, k=3, std=0.3, with_target=bundle.with_target)
    probe = ExploitationProbe(_RecordedActionsAgent(agent, recorded), recorded, ranking)
    outcome = run_seed(episodes, probe, protocol, bundle.render_size, bundle.with_target, 0)
    assert probe.costs.plan and probe.costs.plan.keys() == probe.costs.recorded.keys() == ranking.rows.keys()
    for index, cost in probe.costs.plan.items():
        assert cost == pytest.approx(probe.costs.recorded[index], abs=1e-6)
        assert cost != pytest.approx(probe.costs.zero[index], abs=1e-6)
        # state cost = pos / 20 px + angle / (pi / 9); the recorded actions end within 2 px and 0.02 rad
        assert ranking.rows[index]["true_cost_plan"] < 0.2
        assert ranking.rows[index]["true_cost_best"] <= ranking.rows[index]["true_cost_plan"]
    assert all(trace.success_step is not None for trace in outcome.traces)  # executed, they solve every episode
    # Run past success (for a recording), every episode acts its whole budget and succeeds at the same step.
    past = run_seed(episodes, _RecordedActionsAgent(agent, recorded), protocol, bundle.render_size,
                    bundle.with_target, 0, run_past_success=True)
    assert [tr.success_step for tr in past.traces] == [tr.success_step for tr in outcome.traces]
    assert all(len(tr.actions) == protocol.budget_steps for tr in past.traces)
    assert all(len(tr.actions) == tr.success_step for tr in outcome.traces)


def test_within_budget_reaches_the_cost_and_the_results(checkpoint, tmp_path):
    out = tmp_path / "within"
    assert main(["evaluate", "--seeds", "0", "--checkpoint", str(checkpoint), "--out", str(out), "--execute-blocks",
                 "1", "--cost-over", "min", "--within-budget", *FAST]) == 0
    assert json.loads((out / "results.json").read_text())["cost"]["within_budget"] is True
    plain = tmp_path / "plain"
    assert main(["evaluate", "--seeds", "0", "--checkpoint", str(checkpoint), "--out", str(plain), *FAST]) == 0
    assert "within_budget" not in json.loads((plain / "results.json").read_text())["cost"]  # old fingerprints


def test_strip_steps_spread_over_the_episode():
    assert strip_steps(51) == [0, 7, 14, 21, 29, 36, 43, 50]
    assert strip_steps(3) == [0, 1, 2]  # a short episode shows each frame once
    assert strip_steps(1) == [0]
