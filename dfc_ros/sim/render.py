"""The observer's camera: CartPole state -> grayscale frame, with OpenCV.

One renderer for the observer node, training and evaluation, so the pixels a trained model
saw are the pixels it gets when deployed.

Frame: ``uint8 (H, W)`` = 160 x 360 by default, background 0, cart and pole bright (the
authors invert Gymnasium's frames the same way). Unlike the authors' crop, the whole track
(|x| <= 2.4 m plus the cart's half width) is always in view, so the camera never loses the
cart before the episode ends. Observation = the previous and current frame stacked,
``(2, H, W)``; at reset the first frame is duplicated.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dfc_ros.sim.cartpole import POLE_HALF_LENGTH, X_THRESHOLD

_SHIFT = 4  # sub-pixel bits for cv2 polygon vertices: motion below a pixel still changes pixels
_ONE = 1 << _SHIFT


@dataclass(frozen=True)
class Camera:
    """Camera geometry. ``world_width`` spans the track plus a margin, in metres."""

    height: int = 160
    width: int = 360
    world_width: float = 2 * X_THRESHOLD + 0.6
    cart_width_m: float = 0.5
    cart_height_m: float = 0.3
    pole_width_m: float = 0.1
    track_row_frac: float = 0.8  # track line at this fraction of the height from the top
    track_value: int = 60  # grey levels (background 0)
    cart_value: int = 255
    pole_value: int = 160
    axle_value: int = 100

    @property
    def scale(self) -> float:
        return self.width / self.world_width

    def background(self) -> np.ndarray:
        """The frame without cart and pole: what every frame shows wherever they are not."""
        out = np.zeros((self.height, self.width), np.uint8)
        self._draw_track(out)
        return out

    def _draw_track(self, out: np.ndarray) -> None:
        track_y = self.track_row_frac * self.height
        cv2.line(out, (0, int(track_y)), (self.width - 1, int(track_y)), self.track_value, 1)

    def render(self, state: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Render one state ``(4,)`` into a ``uint8 (H, W)`` frame."""
        if out is None:
            out = np.zeros((self.height, self.width), np.uint8)
        else:
            out.fill(0)
        s = self.scale
        x, theta = float(state[0]), float(state[2])
        track_y = self.track_row_frac * self.height
        cx = x * s + self.width / 2.0
        hw, hh = self.cart_width_m * s / 2, self.cart_height_m * s / 2
        cart = np.array(
            [[cx - hw, track_y - hh], [cx + hw, track_y - hh], [cx + hw, track_y + hh], [cx - hw, track_y + hh]]
        )
        self._draw_track(out)
        cv2.fillConvexPoly(out, np.round(cart * _ONE).astype(np.int32), self.cart_value, cv2.LINE_8, _SHIFT)
        # Pole: a rotated rectangle from the axle (top of the cart), theta measured from vertical.
        length = 2 * POLE_HALF_LENGTH * s
        pw = self.pole_width_m * s / 2
        ax, ay = cx, track_y - hh
        ux, uy = np.sin(theta), -np.cos(theta)  # along the pole
        nx, ny = -uy, ux  # across the pole
        pole = np.array(
            [
                [ax - nx * pw, ay - ny * pw],
                [ax + nx * pw, ay + ny * pw],
                [ax + nx * pw + ux * length, ay + ny * pw + uy * length],
                [ax - nx * pw + ux * length, ay - ny * pw + uy * length],
            ]
        )
        cv2.fillConvexPoly(out, np.round(pole * _ONE).astype(np.int32), self.pole_value, cv2.LINE_8, _SHIFT)
        cv2.circle(out, (int(round(ax * _ONE)), int(round(ay * _ONE))), int(pw * _ONE), self.axle_value, -1,
                   cv2.LINE_8, _SHIFT)
        return out

    def render_batch(self, states: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Render ``(N, 4)`` states into ``uint8 (N, H, W)`` frames (into ``out`` if given)."""
        frames = np.empty((len(states), self.height, self.width), np.uint8) if out is None else out
        if frames.shape != (len(states), self.height, self.width) or frames.dtype != np.uint8:
            want = (len(states), self.height, self.width)
            raise ValueError(f"out must be uint8 {want}, got {frames.dtype} {frames.shape}")
        for i, st in enumerate(states):
            self.render(st, frames[i])
        return frames


DEFAULT_CAMERA = Camera()


def stack_observation(prev_frame: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Two uint8 frames -> float32 observation ``(..., 2, H, W)`` in [0, 1]."""
    return np.stack([prev_frame, frame], axis=-3).astype(np.float32) * (1.0 / 255.0)
