"""VQ-VAE with an ensemble of quantizers over one shared encoder (the paper's Table of
encoder-decoder parameters).

Encoder: ``(N, 2, 160, 360)`` observation -> ``(N, F=8, D=8)`` latent features (a 2 x 4 grid of
8-dim vectors). Quantizer ``v`` (v = 1..6) has ``2**v`` codewords of dimension D shared by the 8
positions, so a message quantized with ``v`` is 8 indices of v bits = 8 v bits. The 6-bit
codebook is trained jointly with the encoder/decoder; the others are fitted afterwards on the
frozen encoder's latents (``fit_codebook``), as the paper does.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TypeGuard, cast

import torch
import torch.nn.functional as F
from torch import nn

from dfc_ros import checkpoint
from dfc_ros.codec.scene import SceneDecoder

N_FEATURES = 8
EMBED_DIM = 8
MAX_BITS = 6
LEVELS = tuple(range(1, MAX_BITS + 1))  # codebook bits per feature that can be sent
DECODERS = ("conv", "scene")  # the paper's transposed-conv decoder; the scene decoder (codec/scene.py)


class Residual(nn.Module):
    def __init__(self, channels: int, hidden: int):
        super().__init__()
        self.block = nn.Sequential(
            nn.ReLU(), nn.Conv2d(channels, hidden, 3, padding=1), nn.ReLU(), nn.Conv2d(hidden, channels, 1)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.block(x)


def _residual_stack(channels: int, hidden: int, n: int) -> nn.Sequential:
    return nn.Sequential(*[Residual(channels, hidden) for _ in range(n)], nn.ReLU())


class Encoder(nn.Module):
    def __init__(self, in_channels: int = 2, hidden: int = 128, res_hidden: int = 32):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, 64, (10, 11), stride=(8, 9), padding=1),  # 160x360 -> 20x40
            nn.ReLU(),
            nn.Conv2d(64, hidden, 12, stride=10, padding=1),  # 20x40 -> 2x4
            nn.ReLU(),
            nn.Conv2d(hidden, hidden, 3, padding=1),
            _residual_stack(hidden, res_hidden, 2),
            nn.Conv2d(hidden, EMBED_DIM, 3, padding=1),
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``(N, 2, H, W)`` in [0, 1] -> ``(N, F, D)`` latent features."""
        z = self.net(obs)  # (N, D, 2, 4)
        return z.flatten(2).transpose(1, 2)


class Decoder(nn.Module):
    def __init__(self, out_channels: int = 2, hidden: int = 128, res_hidden: int = 32):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(EMBED_DIM, hidden, 3, padding=1),
            _residual_stack(hidden, res_hidden, 2),
            nn.Conv2d(hidden, hidden, 3, padding=1),
            nn.ReLU(),
            nn.ConvTranspose2d(hidden, 64, 12, stride=10, padding=1),  # 2x4 -> 20x40
            nn.ReLU(),
            nn.ConvTranspose2d(64, out_channels, (10, 11), stride=(8, 9), padding=1),  # -> 160x360
        )

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """``(N, F, D)`` -> ``(N, 2, H, W)`` reconstruction (logits of [0, 1] pixels)."""
        n = z.shape[0]
        return self.net(z.transpose(1, 2).reshape(n, EMBED_DIM, 2, 4))

    def logits_by_blocks(self, z: torch.Tensor) -> torch.Tensor:
        """``forward`` with the last transposed conv as ``conv_transpose_by_blocks``: the same
        logits up to float rounding, faster on CPU (the whole decoder x1.28 at batch 100 in
        bench/training_speed.py). The decoder of evaluation and of the Level A reward; training
        differentiates ``forward``."""
        *body, last = self.net
        if not blocks_fit(last):
            return self.forward(z)
        x = z.transpose(1, 2).reshape(z.shape[0], EMBED_DIM, 2, 4)
        for layer in body:
            x = x.relu_() if isinstance(layer, nn.ReLU) else layer(x)  # in place: no fresh 20 MB at batch 100
        return conv_transpose_by_blocks(x, last)


def blocks_fit(layer: nn.Module) -> TypeGuard[nn.ConvTranspose2d]:
    """Whether ``conv_transpose_by_blocks`` computes this layer: a plain 2-D transposed conv
    whose kernel is longer than its stride but at most twice it."""
    return (isinstance(layer, nn.ConvTranspose2d) and layer.groups == 1 and layer.dilation == (1, 1)
            and layer.output_padding == (0, 0) and layer.padding_mode == "zeros"
            and all(s < k <= 2 * s for s, k in zip(layer.stride, layer.kernel_size)))


def conv_transpose_by_blocks(x: torch.Tensor, layer: nn.ConvTranspose2d) -> torch.Tensor:
    """``layer(x)`` as one matmul and four block copies/adds (``blocks_fit(layer)`` must hold).

    Input cell (i, j) paints a kernel-sized patch at (i s_h, j s_w). With the kernel at most twice
    the stride, the output is a grid of stride-sized blocks where block (i, j) is the patch's top-left
    part from cell (i, j) plus the overhanging strips of cells (i-1, j), (i, j-1), (i-1, j-1). So:
    all patches in one matmul (the channel sums), then the main parts copied into their blocks and
    the three overhangs added onto the blocks they reach. oneDNN's transposed conv does the same
    sums but is slower at the decoder's last layer (64 -> 2 channels, 10x11 kernel)."""
    n, c, h, w = x.shape
    (sh, sw), (kh, kw) = layer.stride, layer.kernel_size
    ph, pw = cast("tuple[int, int]", layer.padding)  # a pair: blocks_fit's layers have no "same"/"valid"
    co = layer.out_channels
    patches = x.permute(0, 2, 3, 1).reshape(n * h * w, c) @ layer.weight.reshape(c, co * kh * kw)
    patches = patches.view(n, h, w, co, kh, kw).permute(0, 3, 1, 4, 2, 5)  # (n, co, i, ki, j, kj)
    blocks = x.new_empty(n, co, h + 1, sh, w + 1, sw)  # (n, co, block row, row in it, block col, col in it)
    blocks[:, :, h].zero_()  # the last block row and column only get overhangs
    blocks[:, :, :h, :, w].zero_()
    oh, ow = kh - sh, kw - sw
    blocks[:, :, :h, :, :w].copy_(patches[:, :, :, :sh, :, :sw])
    blocks[:, :, 1:, :oh, :w] += patches[:, :, :, sh:, :, :sw]
    blocks[:, :, :h, :, 1:, :ow] += patches[:, :, :, :sh, :, sw:]
    blocks[:, :, 1:, :oh, 1:, :ow] += patches[:, :, :, sh:, :, sw:]
    out_h, out_w = (h - 1) * sh + kh - 2 * ph, (w - 1) * sw + kw - 2 * pw
    full = blocks.view(n, co, (h + 1) * sh, (w + 1) * sw)[:, :, ph:ph + out_h, pw:pw + out_w]
    return full + layer.bias.view(1, co, 1, 1) if layer.bias is not None else full.contiguous()


class Codebook(nn.Module):
    """One quantizer: ``K`` codewords of dimension D, EMA-updated while training jointly."""

    embedding: torch.Tensor  # (K, D) buffers, registered in __init__
    cluster_size: torch.Tensor  # (K,)
    embed_sum: torch.Tensor  # (K, D)

    def __init__(self, bits: int, decay: float = 0.99, eps: float = 1e-5):
        super().__init__()
        self.bits = bits
        self.decay = decay
        self.eps = eps
        k = 2**bits
        self.register_buffer("embedding", torch.randn(k, EMBED_DIM) * 0.1)
        self.register_buffer("cluster_size", torch.zeros(k))
        self.register_buffer("embed_sum", self.embedding.clone())

    @property
    def size(self) -> int:
        return self.embedding.shape[0]

    def indices(self, z: torch.Tensor) -> torch.Tensor:
        """Nearest codeword per feature: ``(N, F, D)`` -> ``(N, F)`` int64."""
        d = (z.unsqueeze(-2) - self.embedding).pow(2).sum(-1)
        return d.argmin(-1)

    def lookup(self, idx: torch.Tensor) -> torch.Tensor:
        return self.embedding[idx]

    @torch.no_grad()
    def ema_update(self, z: torch.Tensor, idx: torch.Tensor) -> None:
        flat = z.reshape(-1, EMBED_DIM)
        onehot = F.one_hot(idx.reshape(-1), self.size).type(flat.dtype)
        self.cluster_size.mul_(self.decay).add_(onehot.sum(0), alpha=1 - self.decay)
        self.embed_sum.mul_(self.decay).add_(onehot.T @ flat, alpha=1 - self.decay)
        n = self.cluster_size.sum()
        size = (self.cluster_size + self.eps) / (n + self.size * self.eps) * n
        self.embedding.copy_(self.embed_sum / size.unsqueeze(1))

    @torch.no_grad()
    def reset_dead(self, z: torch.Tensor, threshold: float = 1e-3) -> int:
        """Move codewords that are (almost) never chosen onto random latents; returns how many."""
        dead = self.cluster_size < threshold
        n_dead = int(dead.sum())
        if n_dead:
            flat = z.reshape(-1, EMBED_DIM)
            pick = flat[torch.randint(0, len(flat), (n_dead,), device=flat.device)]
            self.embedding[dead] = pick
            self.embed_sum[dead] = pick
            self.cluster_size[dead] = 1.0
        return n_dead


# quantize_all's one-op path up to this many rows (measured: faster at batch 1, slower at 64).
SMALL_BATCH: int = 8


class VQVAE(nn.Module):
    """Shared encoder/decoder and one codebook per level (1..6 bits per feature). ``decoder``:
    ``"conv"`` (the paper's) or ``"scene"`` (:class:`~dfc_ros.codec.scene.SceneDecoder`)."""

    decoder: Decoder | SceneDecoder

    def __init__(self, decoder: str = "conv"):
        super().__init__()
        if decoder not in DECODERS:
            raise ValueError(f"decoder must be one of {', '.join(DECODERS)}, got {decoder!r}")
        self.decoder_kind = decoder
        self.encoder = Encoder()
        self.decoder = Decoder() if decoder == "conv" else SceneDecoder()
        self.codebooks = nn.ModuleList([Codebook(b) for b in LEVELS])

    @property
    def levels(self) -> Sequence[Codebook]:
        """The codebooks, 1 to 6 bits (``codebooks`` as the type checker sees it)."""
        return cast("Sequence[Codebook]", self.codebooks)

    def codebook(self, bits: int) -> Codebook:
        if not 1 <= bits <= MAX_BITS:
            raise ValueError(f"codebook bits must be in 1..{MAX_BITS}, got {bits}")
        return self.levels[bits - 1]

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        return self.encoder(obs)

    def quantize(self, z: torch.Tensor, bits: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns (indices ``(N, F)``, quantized ``(N, F, D)``) for one codebook."""
        cb = self.codebook(bits)
        idx = cb.indices(z)
        return idx, cb.lookup(idx)

    def quantize_all(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """All levels at once: indices ``(N, 6, F)`` and quantized ``(N, 6, F, D)``."""
        if len(z) <= SMALL_BATCH:
            return self._quantize_all_small(z)
        idx = torch.stack([cb.indices(z) for cb in self.levels], 1)
        zq = torch.stack([cb.lookup(idx[:, i]) for i, cb in enumerate(self.levels)], 1)
        return idx, zq

    def _quantize_all_small(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``quantize_all`` for a few rows (the observer node's what-ifs): the distances to every
        level's codewords in one op over the 126 concatenated ones (the same sums, so the same
        indices), one lookup. At batch 1 it is 1.5x faster; at training batches, slower."""
        table, sizes, first = self._joint_table()
        d = (z.unsqueeze(-2) - table).pow(2).sum(-1)  # (N, F, 126)
        idx = torch.stack([part.argmin(-1) for part in d.split(sizes, -1)], 1)  # (N, 6, F)
        return idx, table[idx + first]

    def _joint_table(self) -> tuple[torch.Tensor, list[int], torch.Tensor]:
        """The 126 codewords concatenated, the levels' sizes and first rows: made again only when a
        codebook changed (an in-place update or a load bumps its tensor's version)."""
        key = tuple((cb.embedding.data_ptr(), cb.embedding._version) for cb in self.levels)
        if getattr(self, "_joint_key", None) != key:
            sizes = [cb.size for cb in self.levels]
            with torch.no_grad():
                table = torch.cat([cb.embedding for cb in self.levels])  # (126, D)
            self._joint = (table, sizes, torch.tensor([0, *sizes[:-1]]).cumsum(0).view(1, -1, 1))
            self._joint_key = key
        return self._joint

    def decode(self, zq: torch.Tensor) -> torch.Tensor:
        """Quantized features -> reconstructed observation in [0, 1] (for evaluation and rewards:
        the conv decoder by blocks; training differentiates ``self.decoder`` itself)."""
        if isinstance(self.decoder, SceneDecoder):
            return self.decoder(zq)
        return self.decoder.logits_by_blocks(zq).sigmoid_()  # the logits are a fresh tensor

    def forward_train(self, obs: torch.Tensor, bits: int = MAX_BITS, commitment: float = 0.25):
        """Joint training pass through one codebook: returns (straight-through quantized features,
        commitment loss, indices, unquantized latents); decode the first for the reconstruction."""
        z = self.encoder(obs)
        cb = self.codebook(bits)
        idx = cb.indices(z.detach())
        zq = cb.lookup(idx)
        commit = F.mse_loss(z, zq)
        zq_st = z + (zq - z).detach()  # straight-through estimator
        return zq_st, commitment * commit, idx, z


def load_vqvae(path: Path | str) -> VQVAE:
    """A VQ-VAE checkpoint with the decoder its config names (``"conv"`` when it names none)."""
    decoder = checkpoint.load_meta(Path(path)).get("config", {}).get("decoder", "conv")
    if decoder not in DECODERS:
        raise checkpoint.CheckpointError(f"checkpoint {path}: unknown decoder {decoder!r}")
    model = VQVAE(decoder)
    checkpoint.load(model, Path(path))
    return model


def psnr(recon: torch.Tensor, target: torch.Tensor, overwrite_target: bool = False) -> torch.Tensor:
    """Per-sample PSNR in dB for images in [0, 1]: ``(N, ...)`` -> ``(N,)``. With
    ``overwrite_target`` the differences go into ``target`` (no fresh tensor of its size; the
    same result)."""
    diff = target.sub_(recon) if overwrite_target else recon - target
    mse = diff.square_().flatten(1).mean(1).clamp_min(1e-10)
    return -10.0 * torch.log10(mse)


def perplexity(idx: torch.Tensor, k: int) -> float:
    """2**H of the codeword usage frequencies (the paper's codebook-usage measure)."""
    p = torch.bincount(idx.reshape(-1), minlength=k).float()
    p = p / p.sum()
    h = -(p[p > 0] * torch.log2(p[p > 0])).sum()
    return float(2**h)


@torch.no_grad()
def fit_codebook(cb: Codebook, latents: torch.Tensor, iters: int = 50, seed: int = 0) -> None:
    """Fit a codebook to frozen encoder latents ``(M, D)`` by k-means (k-means++ init).

    This minimises the same objective the EMA update converges to, without the decoder.
    """
    g = torch.Generator().manual_seed(seed)
    k = cb.size
    centers = latents[torch.randint(0, len(latents), (1,), generator=g)]
    for _ in range(1, k):
        d = torch.cdist(latents, centers).min(1).values.pow(2)
        centers = torch.cat([centers, latents[torch.multinomial(d / d.sum(), 1, generator=g)]])
    for _ in range(iters):
        assign = torch.cdist(latents, centers).argmin(1)
        sums = torch.zeros_like(centers).index_add_(0, assign, latents)
        counts = torch.bincount(assign, minlength=k).float()
        empty = counts == 0
        centers = torch.where(empty.unsqueeze(1), centers, sums / counts.clamp_min(1).unsqueeze(1))
    assign = torch.cdist(latents, centers).argmin(1)
    counts = torch.bincount(assign, minlength=k).float()
    cb.embedding.copy_(centers)
    # The EMA state that keeps these centres (embedding = embed_sum / cluster_size): with the
    # centres alone as sums, the first EMA update would shrink every codeword towards 0.
    cb.embed_sum.copy_(centers * counts.unsqueeze(1))
    cb.cluster_size.copy_(counts)
