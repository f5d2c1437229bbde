"""A goal-conditioned proposal policy: (current latents, goal latents) -> an action sequence.

Trained by regression on the dataset with hindsight goals (the frame
``horizon * frameskip`` env steps later in the same trajectory is the goal, the
recorded action blocks between them the target), it proposes the kind of
purposeful push the data contains. A planner seeded with it searches around
in-distribution actions, where the world model was trained, instead of
wherever the model happens to be wrong (see ``wag-plan lab check-exploitation``),
as TD-MPC2 seeds its planner with policy samples.

It reads only what the planner is given: the last observed frame's latents and
the goal's (slots normalised with the predictor's statistics, z-scored proprio),
and, when ``horizon_conditioned``, in how many blocks (1 .. horizon) the goal is
to be reached. Why that input: a policy trained only on goals exactly
``horizon`` blocks ahead proposes a full-length push whenever it is asked, so
replanning it every block keeps postponing the arrival; told the blocks left,
it can be run in a closed loop.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from wag_plan.atomic_io import check_config_matches, load_torch_checked
from wag_plan.model.normalization import NormStats

PROPOSAL_KIND = "proposal_policy"


@dataclass(frozen=True)
class ProposalConfig:
    """Shapes and size of the policy MLP.

    horizon blocks of ``action_dim`` z-scored actions (the planner's 5 blocks of
    5 relative actions), from ``n_slots`` x ``slot_dim`` slots and ``proprio_dim``
    proprio of the current frame and of the goal.
    """

    n_slots: int = 4
    slot_dim: int = 128
    proprio_dim: int = 4
    horizon: int = 5
    frameskip: int = 5
    width: int = 512
    hidden_layers: int = 2
    horizon_conditioned: bool = False

    def __post_init__(self) -> None:
        for name, value in dataclasses.asdict(self).items():
            if name != "horizon_conditioned" and value < 1:
                raise ValueError(f"ProposalConfig.{name} must be >= 1, got {value}")

    @property
    def action_dim(self) -> int:
        return 2 * self.frameskip

    @property
    def goal_offset(self) -> int:
        """Env steps from the current frame to the (hindsight) goal."""
        return self.horizon * self.frameskip

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class ProposalPolicy(nn.Module):
    """MLP over [s, g - s, p, g_p - p] (flattened; plus one-hot(blocks to the goal) when horizon
    conditioned) -> (batch, horizon, action_dim) z-scored blocks. A conditioned policy asked to
    arrive in k blocks is trained on its first k blocks only: blocks k + 1 .. horizon are outputs
    no loss constrains, so a plan executed past block k (a late plan asked with ``late_blocks`` 1
    and executed whole) runs untrained actions."""

    def __init__(self, config: ProposalConfig = ProposalConfig()) -> None:
        super().__init__()
        self.config = c = config
        n_in = 2 * (c.n_slots * c.slot_dim + c.proprio_dim) + (c.horizon if c.horizon_conditioned else 0)
        layers: list[nn.Module] = [nn.LayerNorm(n_in)]
        for _ in range(c.hidden_layers):
            layers += [nn.Linear(n_in, c.width), nn.GELU()]
            n_in = c.width
        layers.append(nn.Linear(n_in, c.horizon * c.action_dim))
        self.mlp = nn.Sequential(*layers)

    def forward(self, slots: Tensor, proprio: Tensor, goal_slots: Tensor, goal_proprio: Tensor,
                blocks_to_goal: Tensor | None = None) -> Tensor:
        """slots, goal_slots: (batch, n_slots, slot_dim) normalised; proprio, goal_proprio: (batch, 4)
        z-scored; blocks_to_goal: (batch,) int64 in 1 .. horizon, given exactly when the policy is
        horizon conditioned -> actions (batch, horizon, action_dim), z-scored."""
        c = self.config
        expected = (c.n_slots, c.slot_dim)
        if tuple(slots.shape[1:]) != expected or tuple(goal_slots.shape[1:]) != expected:
            raise ValueError(f"slots must be (batch, {c.n_slots}, {c.slot_dim}), got {tuple(slots.shape)} and "
                             f"{tuple(goal_slots.shape)}")
        if proprio.shape != (slots.shape[0], c.proprio_dim) or goal_proprio.shape != proprio.shape:
            raise ValueError(f"proprio and goal_proprio must be ({slots.shape[0]}, {c.proprio_dim}), got "
                             f"{tuple(proprio.shape)} and {tuple(goal_proprio.shape)}")
        flat, goal = slots.flatten(1), goal_slots.flatten(1)
        parts = [flat, goal - flat, proprio, goal_proprio - proprio]
        if c.horizon_conditioned:
            if blocks_to_goal is None:
                raise ValueError("this proposal policy is horizon conditioned: pass blocks_to_goal (batch,)")
            if blocks_to_goal.shape != (slots.shape[0],):
                raise ValueError(f"blocks_to_goal must be ({slots.shape[0]},), got {tuple(blocks_to_goal.shape)}")
            if blocks_to_goal.is_floating_point() or blocks_to_goal.is_complex():
                raise ValueError(f"blocks_to_goal must be whole blocks (an integer tensor), got {blocks_to_goal.dtype}")
            if int(blocks_to_goal.min()) < 1 or int(blocks_to_goal.max()) > c.horizon:
                raise ValueError(f"blocks_to_goal must lie in 1..{c.horizon}, got {blocks_to_goal.tolist()}")
            parts.append(nn.functional.one_hot(blocks_to_goal.long() - 1, c.horizon).to(flat.dtype))
        elif blocks_to_goal is not None:
            raise ValueError("blocks_to_goal given to a policy that is not horizon conditioned "
                             "(train one with `wag-plan train-proposal --horizon-conditioned`)")
        return self.mlp(torch.cat(parts, dim=-1)).reshape(-1, c.horizon, c.action_dim)


@dataclass(frozen=True)
class LoadedProposal:
    policy: ProposalPolicy
    stats: NormStats
    encoder_hash: str
    epoch: int
    val_loss: float


def proposal_checkpoint(policy: ProposalPolicy, stats: NormStats, encoder_hash: str, epoch: int, val_loss: float,
                        training: dict[str, Any] | None = None) -> dict[str, Any]:
    """A ``weights_only``-loadable dict; ``training`` (optimizer, history) only in last.pt."""
    out = {"kind": PROPOSAL_KIND, "config": policy.config.to_dict(), "norm_stats": stats.to_dict(),
           "encoder_hash": encoder_hash, "epoch": int(epoch), "val_loss": float(val_loss),
           "state_dict": {k: v.detach().cpu() for k, v in policy.state_dict().items()}}
    if training is not None:
        out["training"] = training
    return out


def saved_proposal_config(path: str | os.PathLike, checkpoint: dict[str, Any]) -> ProposalConfig:
    """The checkpoint's config as loaded: a field the file predates takes its default."""
    saved = checkpoint.get("config")
    if not isinstance(saved, dict):
        raise ValueError(f"{path}: proposal checkpoint without a config")
    try:
        return ProposalConfig(**saved)
    except TypeError as err:
        raise ValueError(f"{path}: the checkpoint does not fit a ProposalPolicy: {err}") from err


def load_proposal(path: str | os.PathLike, device: torch.device | str = "cpu",
                  requested: ProposalConfig | None = None) -> LoadedProposal:
    """The policy in eval mode; a config other than ``requested`` is refused with both shown."""
    checkpoint = load_torch_checked(path, PROPOSAL_KIND)
    config = saved_proposal_config(path, checkpoint)
    if requested is not None:
        check_config_matches(path, config.to_dict(), requested.to_dict())
    try:
        policy = ProposalPolicy(config)
        policy.load_state_dict(checkpoint["state_dict"])
    except (TypeError, KeyError, RuntimeError) as err:
        raise ValueError(f"{path}: the checkpoint does not fit a ProposalPolicy: {err}") from err
    policy.to(device).eval()
    return LoadedProposal(policy, NormStats.from_dict(checkpoint["norm_stats"]), str(checkpoint["encoder_hash"]),
                          int(checkpoint["epoch"]), float(checkpoint["val_loss"]))
