"""Digital image compression baseline: each step the observer sends the current camera frame
as a JPEG (OpenCV), after optional downscaling and gray-level reduction; the robot decodes
it, scales it back to the camera size and stacks it with the previous decoded frame (the same
two-frame observation the VQ-VAE sees).

A ``JpegSetting`` is one point of the grid (resize factor, quality, gray levels). The size
counted is the real encoded JPEG byte string (``cv2.imencode``), headers included: that is
what a link would carry.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class JpegSetting:
    scale: float = 0.25  # resize factor per side before encoding (1 = full 160x360)
    quality: int = 30  # JPEG quality 1..100
    gray_levels: int = 256  # gray levels kept before encoding (2..256; 256 = no reduction)

    def __post_init__(self) -> None:
        if not 0.0 < self.scale <= 1.0:
            raise ValueError(f"JPEG scale must be in (0, 1], got {self.scale}")
        if not 1 <= self.quality <= 100:
            raise ValueError(f"JPEG quality must be in 1..100, got {self.quality}")
        if not 2 <= self.gray_levels <= 256:
            raise ValueError(f"gray levels must be in 2..256, got {self.gray_levels}")

    @property
    def name(self) -> str:
        return f"jpeg_s{self.scale:g}_q{self.quality}_g{self.gray_levels}"

    def descriptor(self) -> np.ndarray:
        """What the robot is told about the setting: (scale, quality / 100, log2(levels) / 8)."""
        return np.array([self.scale, self.quality / 100.0, np.log2(self.gray_levels) / 8.0], np.float32)

    def roundtrip(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Encode and decode ``(N, H, W)`` frames: (decoded frames, JPEG sizes in bytes)."""
        return roundtrip_batch(frames, [self] * len(frames))


SETTING_DIM = 3

# The evaluation grid (docs/pipeline.md, "JPEG baseline"): resize x quality x gray levels.
GRID_SCALES = (0.5, 0.25, 0.125)
GRID_QUALITIES = (10, 30, 70)
GRID_GRAY_LEVELS = (4, 256)
GRID = tuple(JpegSetting(s, q, g) for s, q, g in itertools.product(GRID_SCALES, GRID_QUALITIES, GRID_GRAY_LEVELS))

# The dynamic-JPEG observer's choices 1..6 (0 = send nothing; ``envs/system.py: ImageRemoteSystem``),
# smallest first: ~395 .. 918 bytes a frame (results/eval.json). All keep 256 gray levels:
# posterizing saves < 10 % of the bytes and at the smallest scale costs control.
DYNAMIC_PALETTE = (
    JpegSetting(0.125, 30, 256), JpegSetting(0.25, 10, 256), JpegSetting(0.25, 30, 256),
    JpegSetting(0.25, 70, 256), JpegSetting(0.5, 10, 256), JpegSetting(0.5, 70, 256),
)


def _posterize(frame: np.ndarray, levels: int) -> np.ndarray:
    if levels >= 256:
        return frame
    # Evenly spaced levels that keep black and white exact (the scene is mostly both).
    k = np.rint(frame * ((levels - 1) / 255.0))
    return np.rint(k * (255.0 / (levels - 1))).astype(np.uint8)


def encode(frame: np.ndarray, setting: JpegSetting) -> bytes:
    """One ``uint8 (H, W)`` frame -> JPEG bytes."""
    if frame.dtype != np.uint8 or frame.ndim != 2:
        raise ValueError(f"expected a uint8 (H, W) frame, got {frame.dtype} {frame.shape}")
    img = frame
    if setting.scale < 1.0:
        h, w = frame.shape
        size = (max(1, round(w * setting.scale)), max(1, round(h * setting.scale)))
        img = cv2.resize(frame, size, interpolation=cv2.INTER_AREA)
    img = _posterize(img, setting.gray_levels)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, setting.quality])
    if not ok:
        raise RuntimeError("OpenCV could not encode the frame as JPEG")
    return buf.tobytes()


def decode(data: bytes, shape: tuple[int, int]) -> np.ndarray:
    """JPEG bytes -> ``uint8`` frame of ``shape`` (H, W), scaled back up where needed."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ValueError("not a decodable JPEG")
    h, w = shape
    if img.shape != (h, w):
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR)
    return img


def roundtrip_batch(frames: np.ndarray, settings: list[JpegSetting]) -> tuple[np.ndarray, np.ndarray]:
    """Encode and decode each frame of ``(N, H, W)`` with its own setting.

    Returns (decoded frames ``(N, H, W) uint8``, encoded sizes in bytes ``(N,)``).
    """
    out = np.empty_like(frames)
    sizes = np.empty(len(frames), np.int64)
    shape = frames.shape[1:]
    for i, (frame, setting) in enumerate(zip(frames, settings)):
        data = encode(frame, setting)
        sizes[i] = len(data)
        out[i] = decode(data, shape)
    return out, sizes
