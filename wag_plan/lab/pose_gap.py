"""Where the model says a plan takes the block, against where the simulator takes it.

``check-exploitation`` rolls the planner's chosen plan out in the world model and reads the agent
and block poses off the predicted last frame; the same actions are executed in a private copy of
the simulator from the episode's start. The gap between the two (median block px, block angle rad,
agent px) is the model error that planning feels: it is measured on the plans CEM picks, which
are the sequences the model is most wrong about, not on expert windows (``probe-predictor``).

Reading poses off predicted latents needs a decoder from slots to poses:

* an encoder with metric slots (``--kind state`` or ``pose``) holds the poses linearly in its
  slots: ``encoder.poses_from_slots`` reads them exactly on encoded slots and by least squares on
  predicted ones;
* any other encoder needs the ridge readout that ``wag-plan lab fit-pose-readout`` fits on WaG's
  rollouts (``CHECKPOINT/pose_readout.pt``); it is refused for another predictor than the one it
  was fitted on.

Without either, the gap is not reported and the command says how to get one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from wag_plan.evaluation.report.store import file_digest
from wag_plan.encoders.pose_readout import pose_errors
from wag_plan.evaluation.episodes import EvalEpisode, observation_state
from wag_plan.evaluation.protocol import LatentState
from wag_plan.evaluation.world_model.latent_model import PREDICTOR_FILES
from wag_plan.evaluation.world_model.pose_cost import POSE_READOUT_FILE, PoseReadouts, read_pose


class PlanSimulator:
    """Executes relative action sequences from an episode's start in a private simulator, rendered
    as the goal images are (the dataset's setting)."""

    def __init__(self, episodes: list[EvalEpisode], render_size: int, with_target: bool = True) -> None:
        from envs import PushTEnv

        self.episodes = episodes
        self.env = PushTEnv(obs_type="state", action_mode="relative", render_size=render_size,
                            with_target=with_target)

    def final_state(self, index: int, actions: np.ndarray) -> np.ndarray:
        """actions (steps, 2) relative, from episode ``index``'s start -> (7,) the observation state reached."""
        self.env.reset(options={"sim_state": self.episodes[index].start_sim})
        for action in actions:
            self.env.step(action)
        return observation_state(self.env.get_state())

    def render(self, state: np.ndarray) -> np.ndarray:
        return self.env.render_state(state)


@dataclass(frozen=True)
class PredictedPoseReader:
    """Reads poses (B, 5) = agent x, y, block x, y, angle (px, rad) off predicted latent states
    (slots (B, S, D) normalised, proprio (B, 4) z-scored). source: which decoder (module doc)."""

    read: Callable[[LatentState], torch.Tensor]
    source: str

    def __call__(self, state: LatentState) -> np.ndarray:
        return self.read(state).detach().cpu().numpy().astype(np.float64)


def predicted_pose_reader(checkpoint: Path, model: Any, model_name: str) -> tuple[PredictedPoseReader | None, str]:
    """The decoder for ``model``'s predicted latents, or None and why there is none (module doc)."""
    encoder = model.encoder
    if getattr(encoder, "metric_slots", False) and callable(getattr(encoder, "poses_from_slots", None)):
        return PredictedPoseReader(lambda s: encoder.poses_from_slots(model.stats.denormalize_slots(s.slots)),
                                   "the encoder's metric slots"), ""
    path = Path(checkpoint) / POSE_READOUT_FILE
    if not path.is_file():
        return None, (f"no pose decoder: the encoder's slots hold no poses and {path} is missing; fit it with "
                      f"`wag-plan lab fit-pose-readout --checkpoint {checkpoint} --data DATASET`")
    if model_name != "wag":
        return None, f"no pose decoder: {path} was fitted on WaG's rollouts, not on --model {model_name}'s"
    readouts = PoseReadouts.load(path)
    cfg = model.predictor.config
    readouts.check_fits(path, encoder.encoder_hash(), file_digest(Path(checkpoint) / PREDICTOR_FILES["wag"]),
                        cfg.n_slots, cfg.slot_dim)
    weights = torch.as_tensor(readouts.predicted, dtype=torch.float32, device=model.device)
    return PredictedPoseReader(lambda s: read_pose(s.slots.float(), s.proprio.float(), weights), str(path)), ""


class PoseGap:
    """Per episode: the poses read off the model's predicted last frame of the plan, and the poses
    the simulator reaches with the same actions."""

    def __init__(self, reader: PredictedPoseReader, simulator: PlanSimulator) -> None:
        self.reader, self.simulator = reader, simulator
        self.rows: dict[int, dict[str, list[float]]] = {}

    def record(self, ids: list[int], predicted_final: LatentState, actions: np.ndarray) -> None:
        """predicted_final: the model's last predicted frame of each plan (n, S, D) / (n, 4);
        actions: (n, steps, 2) the plans, relative, as executed."""
        poses = self.reader(predicted_final)
        for row, index in enumerate(ids):
            true = self.simulator.final_state(index, actions[row])[:5]
            self.rows[index] = {"predicted_pose": poses[row].tolist(), "true_pose": true.tolist()}

    def summary(self) -> dict[str, Any]:
        """Median agent / block px and block angle rad of predicted against reached poses."""
        predicted = np.array([r["predicted_pose"] for r in self.rows.values()])
        true = np.array([r["true_pose"] for r in self.rows.values()])
        return {"decoder": self.reader.source, "episodes": len(self.rows), **pose_errors(predicted, true)}
