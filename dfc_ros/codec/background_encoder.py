"""The VQ-VAE encoder for a batch of camera frames, computed only where they differ from the
camera's background (training and evaluation's batched encoder; the observer node's one-step
encoder is ``nodes/observer_node.py: StepEncoder``).

The same function as ``Encoder.forward`` on the frames / 255, up to float rounding (~1e-6;
checked in tests, as are identical codeword indices), 2.5-3x faster at a batch of 64 on this
CPU (``bench/training_speed.py``). Cart and pole cover a few percent of a frame; everywhere else the
two stacked frames equal the background, so:

- first conv (2 -> 64, 10x11, stride 8x9: a 20 x 40 grid of cells): only the cells whose
  receptive field sees a pixel that differs from the background are computed, as one matmul
  over their gathered patches. The changed cells are found on the uint8 frames: the XOR with
  the background and the OR over each cell's rows run on 64-bit words (8 pixels at once);
- second conv (64 -> 128, 12x12, stride 10: 8 outputs, a 4.7 MB weight, the dense encoder's
  costliest layer): it is linear, so its output is the background's plus the contribution of
  the changed cells' differences from the background's cells. Each (changed cell, output it
  feeds) pair is one 64 -> 128 product with one 12x12 offset's slice of the weight; the pairs
  are grouped by offset into one batched matmul, so every slice is read once per batch;
- the layers after it (on the 2 x 4 grid) run as the modules do.

The weights are read when the object is made: build a new one after the encoder changes.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from dfc_ros.codec.vqvae import Encoder


class BackgroundEncoder:
    """``encode(prev, cur)``: uint8 frames ``(N, H, W)`` each -> latent features ``(N, F, D)``."""

    def __init__(self, encoder: Encoder, background: np.ndarray):
        net = encoder.net
        conv1, conv2 = net[0], net[2]
        if not self.fits(encoder, background):
            raise ValueError(f"BackgroundEncoder needs a first conv with kernel = stride + 2, padding 1, over a "
                             f"frame that its stride tiles, width a multiple of 8, and a second conv with kernel "
                             f"<= 2 x stride (got {conv1}, {conv2}, frame {background.shape})")
        self.background = np.ascontiguousarray(background, dtype=np.uint8)
        self._background_words = self.background.view(np.uint64)
        self.height, self.width = background.shape
        (self.kh, self.kw), (self.sh, self.sw) = conv1.kernel_size, conv1.stride
        self.grid = (self.height // self.sh, self.width // self.sw)  # first conv's output cells
        w1 = conv1.weight.detach()
        self.w1t = (w1.reshape(w1.shape[0], -1).t() / 255.0).contiguous()  # takes the uint8 pixels as they are
        self.b1 = conv1.bias.detach().clone()
        c1, c2 = conv2.in_channels, conv2.out_channels
        (k2h, k2w), (s2h, s2w), (p2h, p2w) = conv2.kernel_size, conv2.stride, conv2.padding
        self.w2 = conv2.weight.detach().permute(2, 3, 1, 0).reshape(k2h * k2w, c1, c2).contiguous()  # per offset
        self.rest: nn.Module = net[4:]
        with torch.inference_mode():
            bg = torch.from_numpy(self.background).float().div_(255.0)
            h1 = torch.relu(conv1(torch.stack([bg, bg])[None]))  # (1, C1, OH, OW)
            out2 = conv2(h1)[0]  # (C2, O2H, O2W), before its ReLU
        self.h1_background = h1[0].permute(1, 2, 0).contiguous()  # (OH, OW, C1)
        self.out2_background = out2.flatten(1).t().contiguous()  # (O2H * O2W, C2)
        self.outputs = out2.shape[1] * out2.shape[2]
        self.out2_grid = tuple(out2.shape[1:])
        # Per first-layer cell: the (up to 2 x 2) second-layer outputs it feeds, and the kernel offset.
        oh, ow = self.grid
        feeds = torch.full((oh, ow, 4), -1, dtype=torch.long)
        offset = torch.zeros((oh, ow, 4), dtype=torch.long)
        for i in range(oh):
            for j in range(ow):
                q = 0
                for orow in range(out2.shape[1]):
                    for ocol in range(out2.shape[2]):
                        ki, kj = i + p2h - s2h * orow, j + p2w - s2w * ocol
                        if 0 <= ki < k2h and 0 <= kj < k2w:
                            feeds[i, j, q], offset[i, j, q] = orow * out2.shape[2] + ocol, ki * k2w + kj
                            q += 1
        self._feeds, self._offset = feeds, offset

    @staticmethod
    def fits(encoder: Encoder, background: np.ndarray) -> bool:
        conv1 = encoder.net[0]
        (kh, kw), (sh, sw), (ph, pw) = conv1.kernel_size, conv1.stride, conv1.padding
        h, w = background.shape
        conv2 = encoder.net[2]
        # each first-layer cell feeds at most 2 x 2 second-layer outputs (the pair table's 4 slots)
        feeds_few = all(k <= 2 * s for k, s in zip(conv2.kernel_size, conv2.stride))
        return (ph, pw) == (1, 1) and (kh, kw) == (sh + 2, sw + 2) and h % sh == 0 and w % sw == 0 and w % 8 == 0 \
            and conv1.in_channels == 2 and conv1.groups == 1 and conv1.dilation == (1, 1) \
            and isinstance(conv2, nn.Conv2d) and conv2.groups == 1 and conv2.dilation == (1, 1) and feeds_few

    def changed_cells(self, prev: np.ndarray, cur: np.ndarray) -> np.ndarray:
        """``(N, OH, OW)`` bool: the first-layer cells whose receptive field (its stride block and
        one pixel around it) has a pixel of ``prev`` or ``cur`` that differs from the background."""
        n, (oh, ow), sh, sw = len(prev), self.grid, self.sh, self.sw
        bg = self._background_words
        words = (prev.view(np.uint64) ^ bg) | (cur.view(np.uint64) ^ bg)  # (N, H, W / 8): nonzero = changed
        rows = np.bitwise_or.reduce(words.reshape(n, oh, sh, -1), axis=2)
        rows[:, 1:] |= words[:, sh - 1:self.height - 1:sh]  # the row above each block
        rows[:, :-1] |= words[:, sh::sh]  # and the row below
        rows = rows.view(np.uint8).reshape(n, oh, self.width) != 0
        cells = rows.reshape(n, oh, ow, sw).any(3)
        cells[:, :, 1:] |= rows[:, :, sw - 1:self.width - 1:sw]
        cells[:, :, :-1] |= rows[:, :, sw::sw]
        return cells

    def _patches(self, frames: torch.Tensor, n: torch.Tensor, i: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
        """The first conv's input patches ``(M, kh * kw)`` of cells ``(n, i, j)`` of ``frames (N, H, W)``
        (padded only when a border cell changed: cart and pole never reach the border here)."""
        oh, ow = self.grid
        if len(i) and (int(i.min()) < 1 or int(i.max()) > oh - 2 or int(j.min()) < 1 or int(j.max()) > ow - 2):
            frames, origin = torch.nn.functional.pad(frames, (1, 1, 1, 1)), 0
        else:  # every patch lies inside the frame: cell (i, j)'s starts at pixel (s i - 1, s j - 1)
            origin = (self.sh - 1) * frames.stride(1) + (self.sw - 1) * frames.stride(2)
            i, j, oh, ow = i - 1, j - 1, oh - 2, ow - 2
        s = frames.stride()
        view = frames.as_strided((len(frames), oh, ow, self.kh, self.kw), (s[0], s[1] * self.sh, s[2] * self.sw, s[1], s[2]),
                                 frames.storage_offset() + origin)
        return view[n, i, j].reshape(len(n), self.kh * self.kw)

    @torch.no_grad()  # not inference_mode: callers may update the features in place, as the dense path's
    def encode(self, prev: np.ndarray, cur: np.ndarray) -> torch.Tensor:
        """``prev``, ``cur``: the previous and current uint8 frames ``(N, H, W)`` (the observation's
        two channels) -> ``(N, F, D)``, as ``Encoder.forward(stack([prev, cur], 1) / 255)``."""
        prev, cur = np.ascontiguousarray(prev, dtype=np.uint8), np.ascontiguousarray(cur, dtype=np.uint8)
        if prev.shape != cur.shape or prev.shape[1:] != (self.height, self.width):
            raise ValueError(f"frames must be (N, {self.height}, {self.width}) each, got {prev.shape} and {cur.shape}")
        batch = len(prev)
        n, i, j = torch.from_numpy(self.changed_cells(prev, cur)).nonzero(as_tuple=True)
        patches = torch.cat([self._patches(torch.from_numpy(f), n, i, j) for f in (prev, cur)], 1).float()
        diff = torch.relu(torch.addmm(self.b1, patches, self.w1t)) - self.h1_background[i, j]  # (M, C1)
        # (changed cell, second-layer output) pairs, grouped by kernel offset
        feeds, offset = self._feeds[i, j], self._offset[i, j]
        valid = feeds >= 0
        cell = torch.arange(len(n)).unsqueeze(1).expand(-1, feeds.shape[1])[valid]
        target = (n.unsqueeze(1) * self.outputs + feeds)[valid]
        offset, order = torch.sort(offset[valid], stable=True)
        cell, target = cell[order], target[order]
        out2 = self.out2_background.repeat(batch, 1)  # (N * outputs, C2)
        if len(offset):
            used, counts = torch.unique_consecutive(offset, return_counts=True)
            group = torch.repeat_interleave(torch.arange(len(used)), counts)
            rank = torch.arange(len(offset)) - torch.repeat_interleave(torch.cumsum(counts, 0) - counts, counts)
            grouped = diff.new_zeros(len(used), int(counts.max()), diff.shape[1])
            grouped[group, rank] = diff[cell]
            out2.index_add_(0, target, torch.bmm(grouped, self.w2[used])[group, rank])
        x = torch.relu(out2).view(batch, self.outputs, -1).transpose(1, 2).reshape(batch, -1, *self.out2_grid)
        return self.rest(x).flatten(2).transpose(1, 2)
