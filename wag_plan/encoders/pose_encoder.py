"""A keypoint encoder whose slots ARE object poses, laid out so that latent distance is pose distance.

    frame (B, 3, 64, 64)
      -> patchify (stride 4), dilated 3 x 3 convolutions (receptive field > the T)  (B, C, 16, 16)
      -> per keypoint and cell a logit and an offset; softmax mean of cell + offset  (B, K, 2) world px
         keypoint 0: the agent's centre; 1..: fixed points of the T (BLOCK_KEYPOINTS)
      -> agent = keypoint 0; block pose = least-squares rigid fit (2-D Procrustes) of the T's
         keypoints                                                           (B, 5) pose
      -> slots (B, 4, 128): a fixed orthonormal embedding of per-slot pose features

The slot layout (features, embedding, metric) is ``pose_slots``'s, shared with the state encoder:
the squared distance between two frames' slots is their pose error in units of the success thresholds.

Trained by regression of the keypoints on frames with known poses (random renders and, where given,
a dataset's frames: the simulator's poses supervise training, never planning). ``decode`` draws each
object's template at the pose its slot holds, so the slots can be scored with the decomposition
metrics of the slot encoders and shown in videos.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from envs.geometry import SUCCESS_ANGLE_RAD, SUCCESS_POS_PX, WORLD_SIZE
from envs.render import PushTRenderer
from wag_plan.encoders import pose_slots
from wag_plan.encoders.pose_slots import N_SLOTS, pose_embedding
from wag_plan.encoders.protocol import hash_config_and_weights
from wag_plan.encoders.slot_attention import pixels_to_tensor

POSE_KIND = "pose_encoder"

# Points of the T in its body frame (px; the origin is the crossbar's outer edge midpoint): both
# crossbar ends, its middle, and two points down the stem. Spread over the whole T, so the fitted
# angle averages the error of far-apart points.
BLOCK_KEYPOINTS = np.array([(-50.0, 15.0), (0.0, 15.0), (50.0, 15.0), (0.0, 60.0), (0.0, 105.0)])


@dataclass(frozen=True)
class PoseEncoderConfig:
    image_size: int = 64
    slot_dim: int = 128
    channels: int = 24          # CNN width (24: ~5k frames/s on 2 cores; benchmarks/encoder.py)
    stride: int = 4             # heatmap grid = image_size / stride (the first layer's kernel and stride)
    dilations: tuple[int, ...] = (1, 2, 4)   # the 3 x 3 layers on the heatmap grid
    pos_scale_px: float = SUCCESS_POS_PX        # s: 20 px of position = one unit of latent distance
    angle_scale_rad: float = SUCCESS_ANGLE_RAD  # 1 / r: pi/9 of block angle = one unit
    block_weight: float = 1.0                   # w: the block's features against the agent's
    embedding_seed: int = 0

    def __post_init__(self) -> None:
        if self.image_size % self.stride:
            raise ValueError(f"image_size {self.image_size} must be divisible by stride {self.stride}")
        pose_slots.check_scales(self)
        object.__setattr__(self, "dilations", tuple(int(d) for d in self.dilations))

    @property
    def grid(self) -> int:
        return self.image_size // self.stride

    @property
    def n_keypoints(self) -> int:
        return 1 + len(BLOCK_KEYPOINTS)


def block_keypoints(poses: torch.Tensor) -> torch.Tensor:
    """poses (..., >=5) agent x, y, block x, y, angle -> (..., 1 + K, 2) world px keypoints."""
    kp = torch.as_tensor(BLOCK_KEYPOINTS, dtype=poses.dtype, device=poses.device)
    c, s = torch.cos(poses[..., 4:5]), torch.sin(poses[..., 4:5])
    # pymunk's local_to_world: rotate about the body origin, then translate.
    x = poses[..., 2:3] + c * kp[:, 0] - s * kp[:, 1]
    y = poses[..., 3:4] + s * kp[:, 0] + c * kp[:, 1]
    block = torch.stack([x, y], dim=-1)
    return torch.cat([poses[..., None, 0:2], block], dim=-2)


def fit_block_pose(points: torch.Tensor) -> torch.Tensor:
    """points (..., K, 2) world px of BLOCK_KEYPOINTS -> (..., 3) block x, y, angle (least squares)."""
    kp = torch.as_tensor(BLOCK_KEYPOINTS, dtype=points.dtype, device=points.device)
    kc = kp - kp.mean(0)
    centre = points.mean(-2)
    p = points - centre[..., None, :]
    # The rotation maximising sum <R kc_i, p_i>: atan2 of the summed cross and dot products.
    dot = (kc[:, 0] * p[..., 0] + kc[:, 1] * p[..., 1]).sum(-1)
    cross = (kc[:, 0] * p[..., 1] - kc[:, 1] * p[..., 0]).sum(-1)
    angle = torch.atan2(cross, dot)
    c, s = torch.cos(angle), torch.sin(angle)
    mx, my = kp.mean(0)
    x = centre[..., 0] - (c * mx - s * my)
    y = centre[..., 1] - (s * mx + c * my)
    return torch.stack([x, y, angle], dim=-1)


class PoseSlotEncoder(nn.Module):
    """Keypoint CNN + pose slots. Implements :class:`~wag_plan.encoders.protocol.ObjectEncoder`."""

    kind = POSE_KIND
    n_slots = N_SLOTS
    # The squared distance between two frames' slots is their pose error in units of the success
    # thresholds (module doc): the latent cost reads the slot term in that metric (costs.LatentCost).
    metric_slots = True

    def __init__(self, config: PoseEncoderConfig = PoseEncoderConfig()) -> None:
        super().__init__()
        self.config = config
        self.slot_dim = config.slot_dim
        c = config.channels
        # A patchifying first layer (kernel = stride): the cheapest way to the coarse grid.
        layers: list[nn.Module] = [nn.Conv2d(3, c, config.stride, stride=config.stride), nn.ReLU(inplace=True)]
        for d in config.dilations:
            layers += [nn.Conv2d(c, c, 3, padding=d, dilation=d), nn.ReLU(inplace=True)]
        # Per keypoint and cell: a logit and an (x, y) offset from the cell centre, so the keypoint
        # is placed to a fraction of a cell by local evidence rather than by a broad heatmap.
        head = nn.Conv2d(c, 3 * config.n_keypoints, 1)
        with torch.no_grad():  # offsets start at 0: the first keypoints are the heatmaps' own means
            head.weight.view(config.n_keypoints, 3, c)[:, 1:] = 0.0
            head.bias.view(config.n_keypoints, 3)[:, 1:] = 0.0
        layers.append(head)
        self.cnn = nn.Sequential(*layers).to(memory_format=torch.channels_last)
        cells = (torch.arange(config.grid, dtype=torch.float32) + 0.5) * (WORLD_SIZE / config.grid)
        self.register_buffer("cell_centres", cells, persistent=False)
        self.register_buffer("embedding", pose_embedding(config), persistent=False)
        self._renderer: PushTRenderer | None = None

    @property
    def device(self) -> torch.device:
        return self.cell_centres.device

    # --- tensors in, tensors out ------------------------------------------------------------
    def heatmaps(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, 3, H, W) in [-1, 1] -> logits (B, K, G*G) over the cells (row-major) and offsets
        (B, K, 2, G*G) from each cell's centre, in cells."""
        out = self.cnn(x.contiguous(memory_format=torch.channels_last))        # (B, 3K, G, G)
        b, _, g, _ = out.shape
        out = out.reshape(b, self.config.n_keypoints, 3, g * g)
        return out[:, :, 0], out[:, :, 1:]

    def keypoints_from_heatmaps(self, logits: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        """-> (B, K, 2) world px: the softmax-weighted mean of cell centre + offset."""
        g = self.config.grid
        p = logits.softmax(-1)
        cell = WORLD_SIZE / g
        cx = self.cell_centres.repeat(g)                                       # row-major: x varies fastest
        cy = self.cell_centres.repeat_interleave(g)
        px = (p * (cx + cell * offsets[:, :, 0])).sum(-1)
        py = (p * (cy + cell * offsets[:, :, 1])).sum(-1)
        return torch.stack([px, py], dim=-1)

    def keypoints(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, 3, H, W) in [-1, 1] -> (B, 1 + K, 2) keypoints in world px."""
        return self.keypoints_from_heatmaps(*self.heatmaps(x))

    def poses_from_keypoints(self, kp: torch.Tensor) -> torch.Tensor:
        """(B, 1 + K, 2) -> (B, 5) agent x, y, block x, y, angle in (-pi, pi]."""
        return torch.cat([kp[:, 0], fit_block_pose(kp[:, 1:])], dim=-1)

    def pose_features(self, poses: torch.Tensor) -> torch.Tensor:
        """(B, >=5) poses -> (B, 4 slots, N_FEATURES) (``pose_slots.pose_features``)."""
        return pose_slots.pose_features(poses, self.config)

    def slots_from_poses(self, poses: torch.Tensor) -> torch.Tensor:
        """(B, >=5) poses -> (B, 4, slot_dim) slots."""
        return pose_slots.slots_from_poses(poses, self.config, self.embedding)

    def poses_from_slots(self, slots: torch.Tensor) -> torch.Tensor:
        """(..., 4, slot_dim) -> (..., 5) the poses the agent and block slots hold (``pose_slots.poses_from_slots``)."""
        return pose_slots.poses_from_slots(slots, self.config, self.embedding)

    # --- the ObjectEncoder protocol -----------------------------------------------------------
    @torch.inference_mode()
    def poses(self, pixels: np.ndarray | torch.Tensor) -> torch.Tensor:
        """(B, H, W, 3) uint8 -> (B, 5) estimated agent x, y, block x, y, angle (float32)."""
        x = pixels_to_tensor(pixels, self.device)
        if x.shape[-1] != self.config.image_size or x.shape[-2] != self.config.image_size:
            raise ValueError(f"the pose encoder reads {self.config.image_size} px frames, got "
                             f"{tuple(x.shape[-2:])} px: render the data at {self.config.image_size} px "
                             f"or train an encoder at this size")
        return self.poses_from_keypoints(self.keypoints(x))

    @torch.inference_mode()
    def encode(self, pixels: np.ndarray | torch.Tensor | None = None,
               state: np.ndarray | torch.Tensor | None = None) -> torch.Tensor:
        """pixels (B, H, W, 3) uint8 -> (B, 4, slot_dim) float32; ``state`` is not read."""
        if pixels is None:
            raise ValueError("the pose encoder reads pixels: give `pixels` (B, H, W, 3) uint8")
        return self.slots_from_poses(self.poses(pixels))

    @property
    def can_decode(self) -> bool:
        return True

    def decode(self, slots: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 4, D) -> recon (B, 3, H, W) in [-1, 1] and one-hot masks (B, 4, H, W): each object's
        template drawn at the pose its slot holds (the renderer, not a learned decoder)."""
        if self._renderer is None:
            self._renderer = PushTRenderer(self.config.image_size)
        poses = self.poses_from_slots(slots).detach().cpu().numpy().astype(np.float64)
        frames = np.stack([self._renderer.frame(p) for p in poses])
        labels = torch.as_tensor(np.stack([self._renderer.mask(p) for p in poses]), dtype=torch.int64)
        masks = F.one_hot(labels, N_SLOTS).permute(0, 3, 1, 2).to(torch.float32)
        return pixels_to_tensor(frames, "cpu").to(slots.device), masks.to(slots.device)

    def encoder_hash(self) -> str:
        return hash_config_and_weights(self.kind, _config_dict(self.config), self.state_dict())

    def checkpoint(self, info: dict[str, Any] | None = None) -> dict[str, Any]:
        return {"kind": self.kind, "config": _config_dict(self.config), "state_dict": self.state_dict(),
                "info": dict(info or {})}

    @classmethod
    def from_checkpoint(cls, ckpt: dict[str, Any]) -> "PoseSlotEncoder":
        cfg = dict(ckpt["config"])
        cfg["dilations"] = tuple(cfg["dilations"])
        enc = cls(PoseEncoderConfig(**cfg))
        enc.load_state_dict(ckpt["state_dict"])
        return enc.eval()


def _config_dict(config: PoseEncoderConfig) -> dict[str, Any]:
    d = asdict(config)
    d["dilations"] = list(config.dilations)  # JSON- and weights_only-friendly
    return d
