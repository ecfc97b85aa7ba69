"""The JPEG link on a batch of episodes (the digital-compression baseline, ``codec/jpeg.py``).

Per step and episode: the observer JPEG-encodes the current camera frame with the episode's
setting; the robot decodes it, stacks it with the previous decoded frame (at an episode's
first step, the frame doubled, as the camera does) and perceives the pair through the frozen
VQ-VAE encoder: 64 unquantized features, plus the setting's descriptor. The robot of variant
``jpeg`` (``agents/robot.py``) acts on that.
"""

from __future__ import annotations

import numpy as np
import torch

from dfc_ros.codec import jpeg
from dfc_ros.codec.vqvae import VQVAE


class JpegLink:
    def __init__(self, vqvae: VQVAE, n: int, height: int, width: int):
        self.vqvae = vqvae.eval()
        self.n = n
        self.last = np.zeros((n, height, width), np.uint8)  # robot side: the last decoded frame
        self.sizes = np.zeros(n, np.int64)  # bytes of this step's JPEGs

    @torch.no_grad()
    def receive(self, frames: np.ndarray, first: np.ndarray, settings: list[jpeg.JpegSetting],
                commit: bool = True) -> torch.Tensor:
        """Send ``frames (N, H, W)``; returns the robot's input ``(N, 64 + 3)``. With
        ``commit=False`` the robot-side memory is left as it was (a look ahead)."""
        decoded, sizes = jpeg.roundtrip_batch(frames, settings)
        prev = np.where(first[:, None, None], decoded, self.last)
        obs = torch.from_numpy(np.stack([prev, decoded], 1)).float().mul_(1.0 / 255.0)
        z = self.vqvae.encode(obs).reshape(self.n, -1)
        desc = torch.from_numpy(np.stack([s.descriptor() for s in settings]))
        if commit:
            self.last, self.sizes = decoded, sizes
        return torch.cat([z, desc], 1)
