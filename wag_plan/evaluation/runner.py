"""``evaluate(options)``: everything ``wag-plan evaluate`` does, callable from Python.

Per seed: draw the episodes, run them (evaluation.loop), summarise and save the seed (resumable),
film the first seed's first episodes (--video) and record them (--record); then the table and
``OUT/results.json`` (evaluation.report.summary).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from wag_plan.device import apply_threads
from wag_plan.evaluation.agents.build import build_agent
from wag_plan.evaluation.episodes import EpisodeBundle, build_episodes, load_bundle, valid_start_rows
from wag_plan.evaluation.loop import run_seed
from wag_plan.evaluation.options import EvaluateOptions, episodes_path
from wag_plan.evaluation.report.store import ResultStore, file_digest
from wag_plan.evaluation.report.summary import format_table, overall_summary, seed_summary
from wag_plan.evaluation.world_model.latent_model import BUNDLE_FILE

HISTORY_PADDING = ("episode start: missing history frames repeat the start frame, missing actions are the "
                   "zero relative action (the agent stood still), z-scored by the model; the repeated frames "
                   "keep the start's proprio, velocity included, so a moving start is padded with a history "
                   "no still agent would give")
GOAL_REPLAY = ("goal = the recorded start snapshot restored exactly, then the goal_offset (25) recorded absolute targets "
               "(action_abs, the values the collector executed) replayed in an absolute-mode env; goal image "
               "rendered from it at the dataset's render settings, goal proprio from its state")


def evaluate(opts: EvaluateOptions, log: Any = print) -> dict[str, Any]:
    """Run (or resume) the evaluation; print the table; write ``OUT/results.json``. Returns the summary."""
    t0 = time.perf_counter()
    # Refused here, not in EvaluateOptions: check-exploitation ranks the policy's neighbours with these costs.
    unscored = [flag for flag, given in (("--ensemble", bool(opts.ensemble)), ("--cost pose", opts.cost.space == "pose"))
                if given]
    if opts.planner == "policy" and unscored:
        raise ValueError(f"--planner policy executes the proposal policy's actions and scores none, so "
                         f"{' and '.join(unscored)} would change nothing; drop {'it' if len(unscored) == 1 else 'them'} "
                         "or choose a planner that searches (e.g. icem-policy)")
    protocol = opts.protocol
    bundle_path = episodes_path(opts)
    bundle = load_bundle(bundle_path)
    n_rows = len(valid_start_rows(bundle.episode_ends, protocol.goal_offset))
    if protocol.episodes_per_seed > n_rows:
        raise ValueError(f"--episodes {protocol.episodes_per_seed} is more than the {n_rows} start rows "
                         f"(with a goal {protocol.goal_offset} steps ahead) of {bundle_path}")
    old_threads = torch.get_num_threads()
    apply_threads(opts.runtime.threads)  # None leaves torch's own (one per core); below 1 is refused
    try:
        agent, header, digests = build_agent(opts, bundle)
        with torch.inference_mode():
            return _evaluate(opts, bundle, bundle_path, agent, header, digests, t0, log)
    finally:
        torch.set_num_threads(old_threads)


def _evaluate(opts: EvaluateOptions, bundle: EpisodeBundle, bundle_path: Path, agent: Any, header: dict[str, Any],
              digests: dict[str, str], t0: float, log: Any) -> dict[str, Any]:
    from tqdm import tqdm

    protocol = opts.protocol
    header = {"kind": "wag_plan_evaluation", **header, "checkpoint": str(opts.checkpoint),
              "episodes_file": str(bundle_path), "protocol": dataclasses.asdict(protocol),
              "history_padding": HISTORY_PADDING, "goal_replay": GOAL_REPLAY,
              "success": "pos_error (agent + block xy, L2) < 20 px and angle_error < pi/9 at ANY step 0..budget"}
    if opts.record_past_success:  # other final errors, so another result (absent: older fingerprints hold)
        header["runs_past_success"] = True
    fingerprint = {k: v for k, v in header.items() if k not in ("device", "checkpoint", "episodes_file")}
    fingerprint["files"] = {**digests, BUNDLE_FILE: file_digest(bundle_path)}
    out = Path(opts.out) if opts.out is not None else opts.default_out()
    store = ResultStore(out, fingerprint, resume=opts.resume)
    results, videos_done = [], opts.video is None
    if opts.record is not None:
        from wag_plan.data.record import check_record_target, has_seed_episodes

        check_record_target(opts.record)
        unrecorded = [s for s in opts.seeds if store.load_seed(s) is not None and not has_seed_episodes(opts.record, s)]
        if unrecorded:
            raise ValueError(f"seeds {unrecorded} are resumed from {out} but were run without --record {opts.record}, "
                             "so their executed actions are gone; pass --no-resume or another --out")
    if not videos_done:
        from wag_plan.evaluation.report.video import check_video_writable

        check_video_writable(Path(opts.video))
    try:
        for seed in opts.seeds:
            saved = store.load_seed(seed)
            if saved is not None:
                log(f"seed {seed}: resumed from {store.seed_path(seed)}")
                results.append(saved)
                continue
            episodes = build_episodes(bundle, seed, protocol.episodes_per_seed, protocol.goal_offset)
            with tqdm(total=protocol.budget_steps, desc=f"seed {seed}", unit="step", disable=not opts.progress,
                      leave=True) as bar:
                def on_step(done: int, successes: int) -> None:
                    bar.n = done
                    bar.set_postfix(success=f"{successes}/{len(episodes)}", refresh=False)
                    bar.refresh()

                outcome = run_seed(episodes, agent, protocol, bundle.render_size, bundle.with_target, seed, on_step,
                                   run_past_success=opts.record_past_success)
            result = seed_summary(seed, outcome)
            if opts.record is not None:
                _save_executed(opts.record, seed, outcome)
            # Per seed: a resumed run may have planned its earlier seeds on another device.
            result["device"] = header.get("device", "cpu")
            trace = getattr(agent, "cost_trace", None)
            if trace is not None:
                result["cost_over_iterations"] = trace.pop()
            store.save_seed(seed, result)
            results.append(result)
            if not videos_done:
                from wag_plan.evaluation.report.video import write_videos

                paths = write_videos(Path(opts.video), outcome, agent, protocol, opts.video_episodes,
                                     bundle.render_size, bundle.with_target)
                log(f"videos: {len(paths)} written to {opts.video}")
                videos_done = True
    finally:
        close = getattr(agent, "close", None)
        if close is not None:
            close()
    if not videos_done:
        log("videos: every seed was resumed, so no episode was run to film; pass --no-resume to film one")
    summary = overall_summary(results, header, time.perf_counter() - t0)
    path = store.save_results(summary)
    log(format_table(summary))
    log(f"results: {path}")
    if opts.record is not None:
        _write_record(opts, header, bundle.render_size, log)
    return summary


def _save_executed(record: Path, seed: int, outcome: Any) -> None:
    from wag_plan.data.record import ExecutedEpisode, save_seed_episodes

    save_seed_episodes(record, seed, [
        ExecutedEpisode(ep.start_sim, np.asarray(tr.actions, np.float32).reshape(-1, 2), ep.goal_state)
        for ep, tr in zip(outcome.episodes, outcome.traces)])


def _write_record(opts: EvaluateOptions, header: dict[str, Any], render_size: int, log: Any) -> None:
    from wag_plan.data.record import load_seed_episodes, record_dataset

    episodes = [e for seed in opts.seeds for e in load_seed_episodes(opts.record, seed)]
    source = {"seed": opts.seeds[0], "seeds": list(opts.seeds), "checkpoint": str(opts.checkpoint),
              "episodes_file": header["episodes_file"], "model": opts.model, "planner": opts.planner,
              "planner_budget": header.get("planner_budget"), "protocol": header["protocol"]}
    meta = record_dataset(episodes, opts.record, render_size, source)
    log(f"recorded {len(episodes)} executed episodes ({meta['splits']['train']['steps']} train + "
        f"{meta['splits']['val']['steps']} val rows) in {opts.record}")
