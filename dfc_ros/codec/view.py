"""What the robot's features look like as a picture: received codewords -> decoded camera frame.

The robot never decodes (it acts on the codewords themselves); this is for people: the viewer
node's ``/dfc/reconstruction`` topic and ``dfc bag video``. A message of v bits is unpacked,
looked up in the 2**v-word codebook and run through the VQ-VAE decoder; the decoder outputs the
observation's two stacked frames, and the current one (channel 1) is the picture. A step with
no transmission (v = 0) shows the last picture received in the episode ("held"), black before
the first.
"""

from __future__ import annotations

import numpy as np
import torch

from dfc_ros.codec import wire
from dfc_ros.codec.vqvae import VQVAE


class Reconstructor:
    """Decodes received payloads into ``uint8 (H, W)`` frames, holding the last one per episode."""

    def __init__(self, vqvae: VQVAE, height: int = 160, width: int = 360) -> None:
        self.vqvae = vqvae.eval()
        self.height, self.width = height, width
        self._held: dict[int, tuple[int, np.ndarray]] = {}  # episode -> (step it was received, frame)
        self._black = np.zeros((height, width), np.uint8)

    @torch.inference_mode()
    def decode(self, bits: int, payload: bytes) -> np.ndarray:
        """The decoded current frame of one message with a payload (``bits`` 1..6)."""
        idx = torch.from_numpy(wire.unpack(payload, bits))
        zq = self.vqvae.codebook(bits).lookup(idx).unsqueeze(0)  # (1, F, D)
        recon = self.vqvae.decode(zq)[0, 1]  # (H, W) in [0, 1]: the current frame
        return (recon * 255.0).round_().to(torch.uint8).numpy()

    def frame(self, episode: int, step: int, bits: int, payload: bytes) -> tuple[np.ndarray, int | None]:
        """The picture for one Features message and the step it was received at (None: nothing
        received yet in the episode). Raises ``wire.PayloadError`` on a malformed payload."""
        if bits:
            img = self.decode(bits, payload)
            self._held[episode] = (step, img)
            if len(self._held) > 16:  # episodes in flight are few; drop the oldest
                del self._held[min(self._held)]
            return img, step
        held = self._held.get(episode)
        return (held[1], held[0]) if held is not None else (self._black, None)
