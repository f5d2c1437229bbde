"""Headless OpenCV rendering of PushT frames and ground-truth object masks.

The look follows the reference renderer (gym-pusht's pygame debug draw): white
background, light-grey walls 4 px wide, the light-green goal-zone T, the
agent as a royal-blue disc of radius 15 with a lighter disc of radius 11
inside, and the block's two boxes filled light slate grey with 4 px darker
outlines centred on their edges (so the block shows 2 px larger than its
physics shape, as in the reference).

Frames are drawn at ``supersample`` times the output size with anti-aliased,
sub-pixel-precise polygons and then area-averaged down, which gives smooth
edges at 64 px. Masks are drawn at the output size without anti-aliasing, from
the same shapes in the same order, so a mask pixel names the object that covers
the pixel centre.

Any state draws: a body whose pose is not finite, or that lies wholly more than
one frame width outside the frame, is left out (it would cover no pixel, and its
fixed-point coordinates could overflow OpenCV's int32), so the physics can carry
the agent or the block anywhere without the renderer raising.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from envs.geometry import AGENT_RADIUS, GOAL_ZONE_POSE, T_CROSSBAR, T_STEM, WORLD_SIZE, t_polygons
from envs.physics import WALL_RADIUS, WALL_SEGMENTS

BACKGROUND_RGB = (255, 255, 255)
WALL_RGB = (211, 211, 211)          # LightGray
GOAL_ZONE_RGB = (144, 238, 144)     # LightGreen
BLOCK_FILL_RGB = (143, 163, 184)    # 1.2 x LightSlateGray, the reference's polygon fill
BLOCK_EDGE_RGB = (119, 136, 153)    # LightSlateGray
AGENT_RGB = (65, 105, 225)          # RoyalBlue
AGENT_INNER_RGB = (78, 126, 255)    # 1.2 x RoyalBlue (clipped), the reference's inner disc

AGENT_INNER_RADIUS = AGENT_RADIUS - 4.0
BLOCK_EDGE_HALF_WIDTH = 2.0  # the reference strokes each box edge with a 4 px wide line

# Object ids of the ground-truth masks.
MASK_BACKGROUND, MASK_GOAL_ZONE, MASK_BLOCK, MASK_AGENT = 0, 1, 2, 3

_SHIFT = 4  # OpenCV fixed-point bits: sub-pixel vertex precision
_ONE = 1 << _SHIFT


def _grown_box(box: np.ndarray, amount: float) -> np.ndarray:
    """An axis-aligned box (4, 2) in the block frame, grown by ``amount`` px on every side."""
    centre = box.mean(axis=0)
    return centre + (box - centre) + np.sign(box - centre) * amount


# Block-frame outlines: the stroke's outer boundary and the fill left inside the stroke.
_BOX_OUTER = tuple(_grown_box(b, BLOCK_EDGE_HALF_WIDTH) for b in (T_CROSSBAR, T_STEM))
_BOX_INNER = tuple(_grown_box(b, -BLOCK_EDGE_HALF_WIDTH) for b in (T_CROSSBAR, T_STEM))
_BOX_VERTICES = np.vstack(_BOX_OUTER + _BOX_INNER)  # (16, 2): crossbar, stem outer; crossbar, stem inner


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
        self.size = int(size)
        self.with_target = bool(with_target)
        self.supersample = int(supersample)
        canvas = self.size * self.supersample
        self._scale = canvas / WORLD_SIZE
        self._mask_scale = self.size / WORLD_SIZE
        self._background = np.empty((canvas, canvas, 3), dtype=np.uint8)
        self._background[:] = BACKGROUND_RGB
        self._draw_static(self._background, self._scale)
        self._mask_background = np.zeros((self.size, self.size), dtype=np.uint8)
        if self.with_target:
            cv2.fillPoly(self._mask_background, self._fixed_many(t_polygons(*GOAL_ZONE_POSE), self._mask_scale),
                         MASK_GOAL_ZONE, cv2.LINE_8, _SHIFT)
        self._agent_radius = int(round(AGENT_RADIUS * self._scale * _ONE))
        self._agent_inner_radius = int(round(AGENT_INNER_RADIUS * self._scale * _ONE))
        self._mask_agent_radius = int(round(AGENT_RADIUS * self._mask_scale * _ONE))

    # --- drawing primitives -----------------------------------------------------
    @staticmethod
    def _fixed_many(polys, scale: float) -> list[np.ndarray]:
        # Pixel centres sit at integer coordinates in OpenCV: shift by half a pixel.
        return [np.round((np.asarray(p) * scale - 0.5) * _ONE).astype(np.int32) for p in polys]

    @staticmethod
    def _fixed_point(x: float, y: float, scale: float) -> tuple[int, int]:
        return int(round((x * scale - 0.5) * _ONE)), int(round((y * scale - 0.5) * _ONE))

    def _draw_static(self, img: np.ndarray, scale: float) -> None:
        # Each wall is a capsule of radius 2 px: a sub-pixel rectangle plus round caps, so its
        # drawn width is right at every size (a cv2.line width is a whole number of pixels).
        radius = int(round(WALL_RADIUS * scale * _ONE))
        for a, b in WALL_SEGMENTS:
            a, b = np.array(a, dtype=np.float64), np.array(b, dtype=np.float64)
            normal = np.array([a[1] - b[1], b[0] - a[0]]) / np.hypot(*(b - a)) * WALL_RADIUS
            rect = np.stack([a + normal, b + normal, b - normal, a - normal])
            cv2.fillPoly(img, self._fixed_many([rect], scale), WALL_RGB, cv2.LINE_AA, _SHIFT)
            for end in (a, b):
                cv2.circle(img, self._fixed_point(*end, scale), radius, WALL_RGB, -1, cv2.LINE_AA, _SHIFT)
        if self.with_target:
            cv2.fillPoly(img, self._fixed_many(t_polygons(*GOAL_ZONE_POSE), scale), GOAL_ZONE_RGB,
                         cv2.LINE_AA, _SHIFT)

    @staticmethod
    def _near_canvas(x: float, y: float, canvas: int) -> bool:
        """Whether the canvas pixel (x, y) is finite and within one canvas width of the canvas: a
        body drawn near it may cover pixels (every body is smaller than a canvas)."""
        return -canvas <= x <= 2 * canvas and -canvas <= y <= 2 * canvas  # False for nan too

    def _agent_centre(self, x: float, y: float, scale: float, canvas: int) -> tuple[int, int] | None:
        """The agent's fixed-point centre, or None when it is too far out (or not finite) to draw."""
        if not self._near_canvas(x * scale, y * scale, canvas):
            return None
        return self._fixed_point(x, y, scale)

    @classmethod
    def _block_outlines(cls, x: float, y: float, angle: float, scale: float,
                        canvas: int) -> tuple[list[np.ndarray], ...] | None:
        """Fixed-point world outlines of each box's stroke boundary and inner fill, or None when
        the block is too far out (or not finite) to draw."""
        if not (math.isfinite(angle) and cls._near_canvas(x * scale, y * scale, canvas)):
            return None
        c, s = math.cos(angle), math.sin(angle)
        # Rotate about the body origin, translate, scale to pixels: one affine map for all
        # 16 vertices at once (numpy call overhead dominates at this size).
        m = np.array([[c * scale, s * scale], [-s * scale, c * scale]])
        offset = np.array([x * scale - 0.5, y * scale - 0.5])
        # The vertices lie within the block's extent (< 200 px, a fraction of any canvas) of its
        # origin, which is within one canvas width of the canvas: far inside int32.
        px = np.round((_BOX_VERTICES @ m + offset) * _ONE).astype(np.int32)
        return [px[0:4], px[4:8]], [px[8:12], px[12:16]]

    # --- public -----------------------------------------------------------------
    def frame(self, state: np.ndarray) -> np.ndarray:
        """RGB frame (size, size, 3) uint8 of state (agent x, y, block x, y, angle, ...)."""
        ax, ay, bx, by, angle = (float(v) for v in state[:5])
        img = self._background.copy()
        canvas = img.shape[0]
        # Reference draw order: agent before block (the block covers any overlap).
        centre = self._agent_centre(ax, ay, self._scale, canvas)
        if centre is not None:
            cv2.circle(img, centre, self._agent_radius, AGENT_RGB, -1, cv2.LINE_AA, _SHIFT)
            cv2.circle(img, centre, self._agent_inner_radius, AGENT_INNER_RGB, -1, cv2.LINE_AA, _SHIFT)
        outlines = self._block_outlines(bx, by, angle, self._scale, canvas)
        for box_outer, box_inner in zip(*(outlines or ([], []))):  # crossbar, then stem, as the reference
            cv2.fillPoly(img, [box_outer], BLOCK_EDGE_RGB, cv2.LINE_AA, _SHIFT)
            cv2.fillPoly(img, [box_inner], BLOCK_FILL_RGB, cv2.LINE_AA, _SHIFT)
        if self.supersample > 1:
            img = cv2.resize(img, (self.size, self.size), interpolation=cv2.INTER_AREA)
        return img

    def mask(self, state: np.ndarray) -> np.ndarray:
        """Object-id mask (size, size) uint8: 0 background, 1 goal zone, 2 block, 3 agent."""
        ax, ay, bx, by, angle = (float(v) for v in state[:5])
        m = self._mask_background.copy()
        centre = self._agent_centre(ax, ay, self._mask_scale, self.size)
        if centre is not None:
            cv2.circle(m, centre, self._mask_agent_radius, MASK_AGENT, -1, cv2.LINE_8, _SHIFT)
        outlines = self._block_outlines(bx, by, angle, self._mask_scale, self.size)
        if outlines is not None:
            cv2.fillPoly(m, outlines[0], MASK_BLOCK, cv2.LINE_8, _SHIFT)
        return m
