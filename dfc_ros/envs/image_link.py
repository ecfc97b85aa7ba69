"""An image-codec link on a batch of episodes (the digital baselines: JPEG, ``codec/jpeg.py``,
and the neural codec, ``codec/neural.py``).

Per step and episode: the observer encodes the current camera frame with the episode's codec
setting; the robot decodes it, stacks it with the previous decoded frame (at an episode's
first step, the frame doubled, as the camera does) and perceives the pair through the frozen
VQ-VAE encoder: 64 unquantized features, plus the setting's 3-number descriptor. The robot of
variant ``jpeg`` (``agents/robot.py``) acts on that.

A setting is any object with a ``name``, a ``descriptor()`` (what the robot is told about it)
and ``roundtrip(frames) -> (decoded frames, encoded sizes in bytes)``: ``jpeg.JpegSetting``,
``neural.NeuralSetting``. A setting of ``None`` sends nothing (the dynamic-JPEG observer's
skip): the robot gets the features it last perceived again with an all-zero descriptor (no
real setting has one), as the VQ robot gets its held features on silence; the next frame that
arrives is stacked with the last one that did. Before anything arrives in an episode the held
features are zeros.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np
import torch

from dfc_ros.codec.vqvae import EMBED_DIM, N_FEATURES, VQVAE

NO_SETTING = np.zeros(3, np.float32)  # the descriptor of a step with nothing sent


class ImageSetting(Protocol):
    @property
    def name(self) -> str: ...

    def descriptor(self) -> np.ndarray: ...

    def roundtrip(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


def roundtrip_batch(frames: np.ndarray, settings: Sequence[ImageSetting]) -> tuple[np.ndarray, np.ndarray]:
    """Encode and decode each frame of ``(N, H, W)`` with its own setting, one batch per distinct
    setting. Returns (decoded ``(N, H, W) uint8``, encoded sizes in bytes ``(N,)``)."""
    out = np.empty_like(frames)
    sizes = np.empty(len(frames), np.int64)
    groups: dict[str, list[int]] = {}
    for i, s in enumerate(settings):
        groups.setdefault(s.name, []).append(i)
    for idx in groups.values():
        out[idx], sizes[idx] = settings[idx[0]].roundtrip(frames[idx])
    return out, sizes


class ImageLink:
    def __init__(self, vqvae: VQVAE, n: int, height: int, width: int):
        self.vqvae = vqvae.eval()
        self.n = n
        self.last = np.zeros((n, height, width), np.uint8)  # robot side: the last decoded frame
        self.held = torch.zeros(n, N_FEATURES * EMBED_DIM)  # robot side: what it last perceived
        self.fresh = np.ones(n, bool)  # nothing received yet this episode
        self.sizes = np.zeros(n, np.int64)  # bytes of this step's encoded frames (0 = nothing sent)

    @torch.no_grad()
    def receive(self, frames: np.ndarray, first: np.ndarray, settings: Sequence[ImageSetting | None],
                commit: bool = True) -> torch.Tensor:
        """Send ``frames (N, H, W)`` (where the setting is not ``None``); returns the robot's
        input ``(N, 64 + 3)``. With ``commit=False`` the robot-side memory is left as it was
        (a look ahead)."""
        sent = np.array([s is not None for s in settings], bool)
        fresh = first | self.fresh
        decoded, held = self.last.copy(), self.held.clone()
        held[torch.from_numpy(first)] = 0.0
        sizes = np.zeros(self.n, np.int64)
        if sent.any():
            i = np.flatnonzero(sent)
            picked = [settings[k] for k in i.tolist()]
            decoded[i], sizes[i] = roundtrip_batch(frames[i], [s for s in picked if s is not None])
            prev = np.where(fresh[i, None, None], decoded[i], self.last[i])
            obs = torch.from_numpy(np.stack([prev, decoded[i]], 1)).float().mul_(1.0 / 255.0)
            held[torch.from_numpy(i)] = self.vqvae.encode(obs).reshape(len(i), -1)
        desc = torch.from_numpy(np.stack([s.descriptor() if s is not None else NO_SETTING for s in settings]))
        if commit:
            self.last, self.held, self.sizes, self.fresh = decoded, held, sizes, fresh & ~sent
        return torch.cat([held, desc], 1)
