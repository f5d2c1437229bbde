"""Headless OpenCV rendering of PushT frames and ground-truth object masks.

Frames are drawn at ``supersample`` times the output size with anti-aliased
polygons and then area-averaged down, which gives smooth edges at 64 px.
Masks are drawn at the output size without anti-aliasing, in the same order,
so each mask pixel names the object whose colour dominates that pixel.
"""

from __future__ import annotations

import cv2
import numpy as np

from envs.geometry import AGENT_RADIUS, GOAL_ZONE_POSE, WORLD_SIZE, t_polygons
from envs.physics import WALL_CORNERS, WALL_RADIUS

BACKGROUND_RGB = (255, 255, 255)
WALL_RGB = (211, 211, 211)
GOAL_ZONE_RGB = (144, 238, 144)
BLOCK_FILL_RGB = (143, 163, 184)
BLOCK_EDGE_RGB = (119, 136, 153)
AGENT_RGB = (65, 105, 225)

# Object ids of the ground-truth masks.
MASK_BACKGROUND, MASK_GOAL_ZONE, MASK_BLOCK, MASK_AGENT = 0, 1, 2, 3

_SHIFT = 4  # OpenCV fixed-point bits: sub-pixel vertex precision
_ONE = 1 << _SHIFT


class PushTRenderer:
    """Draws PushT frames of ``size`` x ``size`` pixels from a pose.

    Arguments:
        size: output side in pixels (64, 96 and 224 are used).
        with_target: draw the fixed green goal-zone T.
        supersample: drawing resolution factor before downscaling (1 disables it).
    """

    def __init__(self, size: int = 64, with_target: bool = True, supersample: int = 2) -> None:
        if size < 8:
            raise ValueError(f"render size must be at least 8 px, got {size}")
        if supersample < 1:
            raise ValueError(f"supersample must be >= 1, got {supersample}")
        self.size = size
        self.with_target = with_target
        self.supersample = supersample
        canvas = size * supersample
        self._scale = canvas / WORLD_SIZE
        self._background = np.empty((canvas, canvas, 3), dtype=np.uint8)
        self._background[:] = BACKGROUND_RGB
        self._draw_static(self._background, self._scale, antialias=True)
        self._mask_background = np.zeros((size, size), dtype=np.uint8)
        if with_target:
            self._fill_t(self._mask_background, GOAL_ZONE_POSE, size / WORLD_SIZE, MASK_GOAL_ZONE, antialias=False)

    # --- drawing primitives -----------------------------------------------------
    @staticmethod
    def _fixed(points: np.ndarray, scale: float) -> np.ndarray:
        # Pixel centres sit at integer coordinates in OpenCV: shift by half a pixel.
        return np.round((points * scale - 0.5) * _ONE).astype(np.int32)

    def _draw_static(self, img: np.ndarray, scale: float, antialias: bool) -> None:
        line = cv2.LINE_AA if antialias else cv2.LINE_8
        corners = np.array(WALL_CORNERS, dtype=np.float64)
        thickness = max(1, int(round(2 * WALL_RADIUS * scale)))
        for a, b in zip(corners, np.roll(corners, -1, axis=0)):
            pa, pb = self._fixed(np.stack([a, b]), scale)
            cv2.line(img, tuple(int(v) for v in pa), tuple(int(v) for v in pb), WALL_RGB, thickness, line, _SHIFT)
        if self.with_target:
            self._fill_t(img, GOAL_ZONE_POSE, scale, GOAL_ZONE_RGB, antialias)

    def _fill_t(self, img: np.ndarray, pose: tuple[float, float, float], scale: float,
                colour: tuple[int, int, int] | int, antialias: bool,
                edge: tuple[int, int, int] | None = None) -> None:
        line = cv2.LINE_AA if antialias else cv2.LINE_8
        polys = [self._fixed(p, scale) for p in t_polygons(*pose)]
        cv2.fillPoly(img, polys, colour, line, _SHIFT)
        if edge is not None:
            cv2.polylines(img, polys, True, edge, 1, line, _SHIFT)

    def _circle(self, img: np.ndarray, x: float, y: float, scale: float, colour: tuple[int, int, int] | int,
                antialias: bool) -> None:
        centre = self._fixed(np.array([[x, y]]), scale)[0]
        radius = int(round(AGENT_RADIUS * scale * _ONE))
        cv2.circle(img, (int(centre[0]), int(centre[1])), radius, colour, -1,
                   cv2.LINE_AA if antialias else cv2.LINE_8, _SHIFT)

    # --- public -----------------------------------------------------------------
    def frame(self, state: np.ndarray) -> np.ndarray:
        """RGB frame (size, size, 3) uint8 of state (agent x, y, block x, y, angle, ...)."""
        s = [float(v) for v in state[:5]]
        img = self._background.copy()
        # Reference draw order: agent before block (the block covers any overlap).
        self._circle(img, s[0], s[1], self._scale, AGENT_RGB, antialias=True)
        self._fill_t(img, (s[2], s[3], s[4]), self._scale, BLOCK_FILL_RGB, antialias=True, edge=BLOCK_EDGE_RGB)
        if self.supersample > 1:
            img = cv2.resize(img, (self.size, self.size), interpolation=cv2.INTER_AREA)
        return img

    def mask(self, state: np.ndarray) -> np.ndarray:
        """Object-id mask (size, size) uint8: 0 background, 1 goal zone, 2 block, 3 agent."""
        s = [float(v) for v in state[:5]]
        scale = self.size / WORLD_SIZE
        m = self._mask_background.copy()
        self._circle(m, s[0], s[1], scale, MASK_AGENT, antialias=False)
        self._fill_t(m, (s[2], s[3], s[4]), scale, MASK_BLOCK, antialias=False)
        return m
