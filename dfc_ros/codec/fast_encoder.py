"""The VQ-VAE encoder computed only where the camera frames differ from the camera's background.

Two forms of the same function as ``Encoder.forward`` on the frames / 255 (up to float rounding,
~1e-6; tests check identical codeword indices): :class:`BackgroundEncoder` for a batch
(training and evaluation, 2.5-3x faster at a batch of 64: ``bench/training_speed.py``) and
:class:`StepEncoder` for one observation (the observer node: ``bench/observer_step.py``).
Cart and pole cover a few percent of a frame; everywhere else the two stacked frames equal the
background, so:

- first conv (2 -> 64, 10x11, stride 8x9: a 20 x 40 grid of cells): only the cells whose
  receptive field sees a pixel that differs from the background are computed, as one matmul
  over their gathered patches (:func:`cells_seeing` is the receptive-field arithmetic both
  forms share);
- second conv (64 -> 128, 12x12, stride 10: 8 outputs, a 4.7 MB weight, the dense encoder's
  costliest layer): it is linear, so its output is the background's plus the kernel applied to
  the changed cells' differences from the background's cells;
- the layers after it run on the 2 x 4 grid (as the modules do, or as :class:`GridLayers`'
  matmuls at batch 1).

The weights are read when the object is made: build a new one after the encoder changes.
"""


from __future__ import annotations

from typing import cast

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dfc_ros.codec.vqvae import Encoder, Residual


def _conv(layer: nn.Module) -> nn.Conv2d:
    """An encoder layer that is a conv (``fits`` checks what these classes rely on)."""
    return cast(nn.Conv2d, layer)


def _padding(conv: nn.Conv2d) -> tuple[int, int]:
    """A conv's padding as (rows, columns): the encoder's convs pad by numbers, not "same"."""
    return cast("tuple[int, int]", conv.padding)


def _bias(conv: nn.Conv2d) -> torch.Tensor:
    if conv.bias is None:
        raise ValueError(f"{conv} has no bias (the encoder's convs all have one)")
    return conv.bias.detach()


def cells_seeing(first: int, last: int, kernel: int, stride: int, padding: int, cells: int) -> tuple[int, int]:
    """The output cells ``(i0, i1)`` (inclusive, clipped to ``0 .. cells - 1``; empty when
    ``i0 > i1``) of a convolution whose receptive field meets input rows ``first .. last``:
    output cell ``i`` sees input rows ``stride * i - padding .. stride * i - padding + kernel - 1``."""
    return max(0, -(-(first + padding - kernel + 1) // stride)), min(cells - 1, (last + padding) // stride)


class BackgroundEncoder:
    """``encode(prev, cur)``: uint8 frames ``(N, H, W)`` each -> latent features ``(N, F, D)``."""

    def __init__(self, encoder: Encoder, background: np.ndarray):
        net = encoder.net
        conv1, conv2 = _conv(net[0]), _conv(net[2])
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
        self.b1 = _bias(conv1).clone()
        c1, c2 = conv2.in_channels, conv2.out_channels
        (k2h, k2w), (s2h, s2w), (p2h, p2w) = conv2.kernel_size, conv2.stride, _padding(conv2)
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
            top, bottom = cells_seeing(i, i, k2h, s2h, p2h, out2.shape[1])
            rows = range(top, bottom + 1)
            for j in range(ow):
                lo, hi = cells_seeing(j, j, k2w, s2w, p2w, out2.shape[2])
                for q, (orow, ocol) in enumerate((r, c) for r in rows for c in range(lo, hi + 1)):
                    ki, kj = i + p2h - s2h * orow, j + p2w - s2w * ocol
                    feeds[i, j, q], offset[i, j, q] = orow * out2.shape[2] + ocol, ki * k2w + kj
        self._feeds, self._offset = feeds, offset

    @staticmethod
    def fits(encoder: Encoder, background: np.ndarray) -> bool:
        conv1, conv2 = _conv(encoder.net[0]), encoder.net[2]
        if not isinstance(conv2, nn.Conv2d):
            return False
        (kh, kw), (sh, sw), (ph, pw) = conv1.kernel_size, conv1.stride, _padding(conv1)
        h, w = background.shape
        # each first-layer cell feeds at most 2 x 2 second-layer outputs (the pair table's 4 slots)
        feeds_few = all(k <= 2 * s for k, s in zip(conv2.kernel_size, conv2.stride))
        return (ph, pw) == (1, 1) and (kh, kw) == (sh + 2, sw + 2) and h % sh == 0 and w % sw == 0 and w % 8 == 0 \
            and conv1.in_channels == 2 and conv1.groups == 1 and conv1.dilation == (1, 1) \
            and conv2.groups == 1 and conv2.dilation == (1, 1) and feeds_few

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
        view = frames.as_strided((len(frames), oh, ow, self.kh, self.kw),
                                 (s[0], s[1] * self.sh, s[2] * self.sw, s[1], s[2]),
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


class GridLayers:
    """The encoder's layers after the second conv (3x3 and 1x1 convs, ReLUs, residual blocks)
    on its small output grid, as matmuls on ``(positions, channels)`` matrices: a 3x3 conv
    gathers each position's 9 neighbours' rows (a zero row stands for the padding) and
    multiplies once. The same function as the modules up to float rounding; at 8 positions
    eager ``conv2d``'s per-call overhead is most of its cost (this layout is also the faster
    operand order for the matmul on this CPU)."""

    def __init__(self, layers: torch.nn.Module, height: int, width: int):
        self.positions = height * width
        pad = self.positions  # index of the zero row
        nb = torch.full((self.positions, 9), pad, dtype=torch.long)
        for i in range(height):
            for j in range(width):
                for k, (di, dj) in enumerate((a, b) for a in (-1, 0, 1) for b in (-1, 0, 1)):
                    if 0 <= i + di < height and 0 <= j + dj < width:
                        nb[i * width + j, k] = (i + di) * width + (j + dj)
        self.neighbours = nb
        self._neighbours_flat = nb.reshape(-1).contiguous()
        self._ext: dict[int, torch.Tensor] = {}  # per channel count: _gather's buffer
        self.ops = self._compile(layers)

    def _compile(self, m: torch.nn.Module) -> list:
        if isinstance(m, torch.nn.Sequential):
            return [op for child in m for op in self._compile(child)]
        if isinstance(m, torch.nn.ReLU):
            return [torch.relu]
        if isinstance(m, Residual):
            block = self._compile(m.block)
            return [lambda x: x + self._run(block, x)]
        if isinstance(m, torch.nn.Conv2d) and m.stride == (1, 1) and m.groups == 1 and m.dilation == (1, 1):
            b = _bias(m).reshape(1, -1).contiguous()
            # (C_out, C, kh, kw) -> (kh * kw * C, C_out): row k * C + c = neighbour k's channel c
            w = m.weight.detach().permute(2, 3, 1, 0).reshape(-1, m.out_channels).contiguous()
            if m.kernel_size == (1, 1) and m.padding == (0, 0):
                return [lambda x: torch.addmm(b, x, w)]
            if m.kernel_size == (3, 3) and m.padding == (1, 1):
                return [lambda x: torch.addmm(b, self._gather(x), w)]
        raise ValueError(f"GridLayers cannot run {m}")

    def _gather(self, x: torch.Tensor) -> torch.Tensor:
        """``(P, C)`` -> ``(P, 9 * C)``: columns ``k * C .. k * C + C - 1`` = neighbour k."""
        ext = self._ext.get(x.shape[1])
        if ext is None:  # (P + 1, C): x and the zero row (the padding)
            ext = self._ext[x.shape[1]] = x.new_zeros(self.positions + 1, x.shape[1])
        ext[:self.positions].copy_(x)
        return torch.index_select(ext, 0, self._neighbours_flat).view(self.positions, -1)  # 2x faster than ext[nb]

    @staticmethod
    def _run(ops: list, x: torch.Tensor) -> torch.Tensor:
        for op in ops:
            x = op(x)
        return x

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """``(P, C)`` -> ``(P, C_out)``."""
        return self._run(self.ops, x)


class StepEncoder:
    """The VQ-VAE encoder for one observation, with the same weights.

    Identical to ``Encoder.forward`` up to float rounding (checked in tests), by these shortcuts:
    - the first conv's output is kept channels-last and zero-padded for the second conv
      (``(H + 2p, W + 2p, C)``), so the second conv's patches (64->128, 12x12, stride 10: a
      4.7 MB weight applied at only 8 output positions) are rows of one strided view, gathered
      by one copy and multiplied once; the layers after it run as ``GridLayers``;
    - with a ``background`` (the camera's uint8 frame without cart and pole) and the call's
      uint8 ``frames`` (the previous and current frame the observation was made of), the first
      conv runs only over the output cells whose receptive field sees a pixel that differs
      from the background: every other cell's output is the background's, computed once. Cart
      and pole cover a small part of the frame, so this skips most of the first conv (the
      changed pixels are found on the uint8 frames with numpy: ~10x cheaper than on tensors),
      and the crop's conv runs as one matmul over its patches, gathered by one strided view
      (unfold where a patch overhangs the frame; either is 2x+ faster than conv2d at this size);
    - likewise the second conv runs only at the output positions whose patch contains a changed
      cell of the first layer's output; the others keep the background's output (cart and pole
      touch 2-4 of the 8 positions, and this layer is the encoder's costliest). At those, being
      linear, it adds to the background's output the kernel applied to the first layer's
      change over the changed rows and columns only (a 12 x 5 block of the 22 x 42 cells,
      typically), so it reads that part of the weight, not all 4.7 MB.
    """

    def __init__(self, encoder: Encoder, background: np.ndarray | None = None):
        net = encoder.net
        self.conv1 = _conv(net[0])
        conv2 = _conv(net[2])
        self.w1t = self.conv1.weight.detach().reshape(self.conv1.out_channels, -1).t().contiguous()
        self.b1 = _bias(self.conv1).reshape(1, -1).contiguous()
        # (kh * kw * C, out) in the channels-last patch order (row, column, channel)
        self.w2t = conv2.weight.detach().permute(2, 3, 1, 0).reshape(-1, conv2.out_channels).contiguous()
        self.b2 = _bias(conv2).reshape(1, -1).contiguous()
        self.p1 = _padding(self.conv1)
        self.k2, self.s2, self.p2 = conv2.kernel_size, conv2.stride, _padding(conv2)
        self.rest_layers = net[4:]
        self.rest: dict[tuple[int, int], GridLayers] = {}  # per grid size (set by the camera)
        self.background = background
        if background is not None:
            bg = torch.from_numpy(background).float().mul_(1.0 / 255.0)
            with torch.inference_mode():
                self.h_background = self._padded(torch.relu(self.conv1(torch.stack([bg, bg])[None])))
                self.h2_background_linear = self._second_conv(self.h_background)  # before its ReLU
                self.h2_background = torch.relu(self.h2_background_linear)

    def _padded(self, h: torch.Tensor) -> torch.Tensor:
        """``(1, C, H, W)`` -> channels-last with the second conv's zero padding."""
        (ph, pw) = self.p2
        return F.pad(h, (pw, pw, ph, ph))[0].permute(1, 2, 0).contiguous()

    def _first_layer(self, obs: torch.Tensor, frames: tuple[np.ndarray, np.ndarray] | None
                     ) -> tuple[torch.Tensor, tuple[int, int, int, int] | None]:
        """The first conv + ReLU as ``(H + 2p, W + 2p, C)`` (see the class doc), and the rows
        and columns (first, last, in that padded array) that can differ from the background's;
        None: all of them; an empty range (first > last): none."""
        if self.background is None or frames is None:
            return self._padded(torch.relu(self.conv1(obs))), None
        changed = (frames[0] != self.background) | (frames[1] != self.background)
        rows, cols = np.flatnonzero(changed.any(1)), np.flatnonzero(changed.any(0))
        if len(rows) == 0:
            return self.h_background, (0, -1, 0, -1)
        (kh, kw), (sh, sw), (ph, pw) = self.conv1.kernel_size, self.conv1.stride, self.p1
        oh, ow = self.h_background.shape[0] - 2 * self.p2[0], self.h_background.shape[1] - 2 * self.p2[1]
        h_in, w_in = obs.shape[-2:]
        # output cell i sees input rows [s i - p, s i - p + k - 1]
        i0, i1 = cells_seeing(int(rows[0]), int(rows[-1]), kh, sh, ph, oh)
        j0, j1 = cells_seeing(int(cols[0]), int(cols[-1]), kw, sw, pw, ow)
        r0, r1 = sh * i0 - ph, sh * i1 - ph + kh  # input rows (exclusive end), may overhang the frame
        c0, c1 = sw * j0 - pw, sw * j1 - pw + kw
        if r0 >= 0 and c0 >= 0 and r1 <= h_in and c1 <= w_in:  # patches as one strided view: 2.6x faster than unfold
            st = obs.stride()
            cells = obs.as_strided((i1 - i0 + 1, j1 - j0 + 1, obs.shape[1], kh, kw),
                                   (st[2] * sh, st[3] * sw, st[1], st[2], st[3]),
                                   obs.storage_offset() + r0 * st[2] + c0 * st[3]).reshape(-1, self.w1t.shape[0])
        else:  # a patch overhangs the frame: pad the crop
            crop = obs[:, :, max(r0, 0):min(r1, h_in), max(c0, 0):min(c1, w_in)]
            crop = F.pad(crop, (max(-c0, 0), max(c1 - w_in, 0), max(-r0, 0), max(r1 - h_in, 0)))
            cells = F.unfold(crop, (kh, kw), stride=(sh, sw))[0].t()  # (cells, C*kh*kw): faster than conv2d here
        h = self.h_background.clone()
        (qh, qw) = self.p2
        h[qh + i0:qh + i1 + 1, qw + j0:qw + j1 + 1] = torch.relu(torch.addmm(self.b1, cells, self.w1t)).reshape(
            i1 - i0 + 1, j1 - j0 + 1, -1)
        return h, (qh + i0, qh + i1, qw + j0, qw + j1)

    def _second_conv(self, h: torch.Tensor) -> torch.Tensor:
        """The second conv (no ReLU) at every output position of the padded channels-last ``h``:
        ``(positions, C)``, its patches gathered by one strided view."""
        (kh, kw), (sh, sw) = self.k2, self.s2
        hp, wp, c = h.shape
        patches = h.as_strided(((hp - kh) // sh + 1, (wp - kw) // sw + 1, kh, kw * c), (sh * wp * c, sw * c, wp * c, 1))
        return torch.addmm(self.b2, patches.reshape(-1, kh * kw * c), self.w2t)

    def _second_layer(self, h: torch.Tensor, changed: tuple[int, int, int, int] | None = None
                      ) -> tuple[torch.Tensor, tuple[int, int]]:
        """The second conv + ReLU as ``(positions, C)`` from the padded channels-last ``h``,
        and its grid (rows, columns). ``changed``: the rows and columns of ``h`` that may
        differ from the background's (see ``_first_layer``); the positions whose patch misses
        them keep the background's output."""
        (kh, kw), (sh, sw) = self.k2, self.s2
        hp, wp, c = h.shape
        oh, ow = (hp - kh) // sh + 1, (wp - kw) // sw + 1
        if changed is None:
            return torch.relu(self._second_conv(h)), (oh, ow)
        r0, r1, c0, c1 = changed
        # output position i reads rows [s i, s i + k - 1]
        i0, i1 = cells_seeing(r0, r1, kh, sh, 0, oh)  # h is padded already
        j0, j1 = cells_seeing(c0, c1, kw, sw, 0, ow)
        if i0 > i1 or j0 > j1:
            return self.h2_background, (oh, ow)
        # Linear: background output + the kernel over (h - background) in the changed block
        # inside this position's patch; one bmm whose batch is the block's kernel rows.
        out = self.h2_background.clone()
        grid = out.view(oh, ow, -1)
        linear = self.h2_background_linear.view(oh, ow, -1)
        diff = h[r0:r1 + 1, c0:c1 + 1] - self.h_background[r0:r1 + 1, c0:c1 + 1]
        w = self.w2t.view(kh, kw * c, -1)  # per kernel row
        for i in range(i0, i1 + 1):
            ra, rb = max(r0, sh * i), min(r1, sh * i + kh - 1)
            for j in range(j0, j1 + 1):
                ca, cb = max(c0, sw * j), min(c1, sw * j + kw - 1)
                part = diff[ra - r0:rb - r0 + 1, ca - c0:cb - c0 + 1].reshape(rb - ra + 1, 1, -1)
                wpart = w[ra - sh * i:rb - sh * i + 1, (ca - sw * j) * c:(cb - sw * j + 1) * c]
                torch.add(linear[i, j], torch.bmm(part, wpart).sum(0)[0], out=grid[i, j]).relu_()
        return out, (oh, ow)

    def __call__(self, obs: torch.Tensor, frames: tuple[np.ndarray, np.ndarray] | None = None) -> torch.Tensor:
        """``obs (1, 2, H, W)`` -> features ``(1, F, D)``; ``frames``: the uint8 frames of ``obs``."""
        h2, grid = self._second_layer(*self._first_layer(obs, frames))
        rest = self.rest.get(grid)
        if rest is None:
            rest = self.rest[grid] = GridLayers(self.rest_layers, *grid)
        return rest(h2).unsqueeze(0)
