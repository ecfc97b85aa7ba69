"""Neural image codec baseline: a learned general-purpose image compressor with a real bitstream.

CompressAI does not install beside this stack (it pins ``numpy<2``; docs/pipeline.md), so this is
its simplest model, Ballé et al. 2018's factorized-prior autoencoder (CompressAI's
``bmshj2018_factorized``), written out: four stride-2 5x5 convolutions with GDN, a
quantized latent ``y_hat = round(y)`` coded with a learnt non-parametric per-channel density
(the "entropy bottleneck"), and the mirror-image decoder with inverse GDN. Training minimises
``lambda * 255^2 * MSE + bits per pixel`` with additive uniform noise for the rounding, as
CompressAI does. The entropy coder is ``constriction``'s range coder (Bamler's well-kept
entropy-coding library); the bytes counted are its real output.

Sizes: one ``uint8 (160, 360)`` frame -> ``y`` of ``(M, 10, 23)``; each latent is coded with
its channel's probability table over the integers ``-R..R`` (values outside are clipped,
and the decoder sees the clipped values, so images and sizes stay consistent).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

SUPPORT_RADIUS = 32  # latents are coded over -R..R


class GDN(nn.Module):
    """Generalized divisive normalization (inverse: multiplicative), Ballé et al. 2016."""

    def __init__(self, channels: int, inverse: bool = False, beta_min: float = 1e-6, gamma_init: float = 0.1):
        super().__init__()
        self.inverse = inverse
        self.beta_min = beta_min
        self.beta = nn.Parameter(torch.ones(channels))
        self.gamma = nn.Parameter(gamma_init * torch.eye(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        beta = self.beta.abs() + self.beta_min  # non-negative, as the normalisation needs
        gamma = self.gamma.abs()
        norm = torch.sqrt(F.conv2d(x * x, gamma[:, :, None, None], beta))
        return x * norm if self.inverse else x / norm


class FactorizedPrior(nn.Module):
    """Per-channel learnt cumulative density (Ballé et al. 2018, appendix 6.1; filters 3,3,3)."""

    def __init__(self, channels: int, filters: tuple[int, ...] = (3, 3, 3), init_scale: float = 10.0):
        super().__init__()
        dims = (1, *filters, 1)
        scale = init_scale ** (1.0 / (len(dims) - 1))
        self.matrices = nn.ParameterList()
        self.biases = nn.ParameterList()
        self.factors = nn.ParameterList()
        for i in range(len(dims) - 1):
            init = float(np.log(np.expm1(1.0 / scale / dims[i + 1])))
            self.matrices.append(nn.Parameter(torch.full((channels, dims[i + 1], dims[i]), init)))
            self.biases.append(nn.Parameter(torch.rand(channels, dims[i + 1], 1) - 0.5))
            if i < len(dims) - 2:
                self.factors.append(nn.Parameter(torch.zeros(channels, dims[i + 1], 1)))

    def _logits_cumulative(self, v: torch.Tensor) -> torch.Tensor:
        """``v (C, 1, K)`` -> logits of the cumulative density at ``v``."""
        logits = v
        for i, (m, b) in enumerate(zip(self.matrices, self.biases)):
            logits = torch.matmul(F.softplus(m), logits) + b
            if i < len(self.factors):
                logits = logits + torch.tanh(self.factors[i]) * torch.tanh(logits)
        return logits

    def likelihood(self, y: torch.Tensor) -> torch.Tensor:
        """P(integer bin around y) per element of ``y (B, C, H, W)``."""
        b, c, h, w = y.shape
        v = y.permute(1, 0, 2, 3).reshape(c, 1, -1)
        lower = self._logits_cumulative(v - 0.5)
        upper = self._logits_cumulative(v + 0.5)
        sign = -torch.sign(lower + upper).detach()  # evaluate in the stable tail
        lik = (torch.sigmoid(sign * upper) - torch.sigmoid(sign * lower)).abs().clamp_min(1e-9)
        return lik.reshape(c, b, h, w).permute(1, 0, 2, 3)

    @torch.no_grad()
    def tables(self, radius: int = SUPPORT_RADIUS) -> np.ndarray:
        """``(C, 2R+1)`` float32 probabilities of the integers -R..R, the tails folded into the
        end bins (a coded value is clipped to the range)."""
        c = self.matrices[0].shape[0]
        grid = torch.arange(-radius, radius + 1, dtype=torch.float32).view(1, 1, -1).expand(c, 1, -1)
        cdf_lo = torch.sigmoid(self._logits_cumulative(grid - 0.5))[:, 0]
        cdf_hi = torch.sigmoid(self._logits_cumulative(grid + 0.5))[:, 0]
        p = (cdf_hi - cdf_lo).clamp_min(0)
        p[:, 0] += cdf_lo[:, 0]
        p[:, -1] += 1 - cdf_hi[:, -1]
        p = p.clamp_min(1e-7)
        return (p / p.sum(1, keepdim=True)).numpy().astype(np.float32)


@dataclass
class NeuralCodecSpec:
    channels: int = 32  # N: width of the hidden layers
    latent: int = 32  # M: latent channels
    height: int = 160
    width: int = 360


def _conv(cin: int, cout: int) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 5, stride=2, padding=2)


def _deconv(cin: int, cout: int) -> nn.ConvTranspose2d:
    return nn.ConvTranspose2d(cin, cout, 5, stride=2, padding=2, output_padding=1)


class NeuralCodec(nn.Module):
    def __init__(self, spec: NeuralCodecSpec | None = None):
        super().__init__()
        self.spec = spec = spec if spec is not None else NeuralCodecSpec()
        n, m = spec.channels, spec.latent
        self.g_a = nn.Sequential(_conv(1, n), GDN(n), _conv(n, n), GDN(n), _conv(n, n), GDN(n), _conv(n, m))
        self.g_s = nn.Sequential(_deconv(m, n), GDN(n, inverse=True), _deconv(n, n), GDN(n, inverse=True),
                                 _deconv(n, n), GDN(n, inverse=True), _deconv(n, 1))
        self.prior = FactorizedPrior(m)
        self._tables: np.ndarray | None = None

    def decode_latent(self, y_hat: torch.Tensor) -> torch.Tensor:
        x = self.g_s(y_hat)
        return x[..., : self.spec.height, : self.spec.width]

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Training pass on ``x (B, 1, H, W)`` in [0, 1]: (reconstruction, bits per pixel),
        the rounding replaced by additive uniform noise."""
        y = self.g_a(x)
        y_tilde = y + torch.empty_like(y).uniform_(-0.5, 0.5)
        bits = -torch.log2(self.prior.likelihood(y_tilde)).sum()
        return self.decode_latent(y_tilde), bits / (x.shape[0] * x.shape[2] * x.shape[3])

    def train(self, mode: bool = True) -> NeuralCodec:
        self._tables = None  # the density may change: rebuild the coding tables when needed
        return super().train(mode)

    def tables(self) -> np.ndarray:
        if self._tables is None or self.training:
            self._tables = self.prior.tables()
        return self._tables

    @torch.no_grad()
    def quantize(self, frames: np.ndarray) -> torch.Tensor:
        """``uint8 (N, H, W)`` -> integer latents ``(N, M, h, w)`` (clipped to -R..R)."""
        x = torch.from_numpy(frames).float().unsqueeze(1).mul_(1.0 / 255.0)
        return torch.round(self.g_a(x)).clamp_(-SUPPORT_RADIUS, SUPPORT_RADIUS)

    @torch.no_grad()
    def reconstruct(self, y_hat: torch.Tensor) -> np.ndarray:
        """Integer latents -> ``uint8 (N, H, W)`` frames."""
        x = self.decode_latent(y_hat).clamp_(0, 1)[:, 0]
        return (x * 255.0).round_().to(torch.uint8).numpy()

    def compress(self, y_hat: torch.Tensor) -> list[bytes]:
        """Entropy-code each frame's latents: one byte string per frame."""
        import constriction

        tables = self.tables()
        model = constriction.stream.model.Categorical(perfect=False)
        n, m, h, w = y_hat.shape
        probs = np.repeat(tables, h * w, axis=0)  # channel-major symbol order
        out = []
        for k in range(n):
            symbols = (y_hat[k].reshape(-1).numpy() + SUPPORT_RADIUS).astype(np.int32)
            enc = constriction.stream.queue.RangeEncoder()
            enc.encode(symbols, model, probs)
            out.append(enc.get_compressed().tobytes())
        return out

    def decompress(self, data: list[bytes]) -> torch.Tensor:
        import constriction

        tables = self.tables()
        model = constriction.stream.model.Categorical(perfect=False)
        m = self.spec.latent
        h, w = _latent_size(self.spec.height), _latent_size(self.spec.width)
        probs = np.repeat(tables, h * w, axis=0)
        ys = []
        for blob in data:
            dec = constriction.stream.queue.RangeDecoder(np.frombuffer(blob, np.uint32).copy())
            symbols = dec.decode(model, probs)
            ys.append(torch.from_numpy(symbols.astype(np.float32) - SUPPORT_RADIUS).view(m, h, w))
        return torch.stack(ys)

    def roundtrip_batch(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Encode and decode each frame: (decoded ``uint8 (N, H, W)``, bitstream sizes in bytes).
        The image is decoded from the quantized latents the bitstream carries (the range coder
        is lossless; ``tests/test_neural_codec.py`` checks the decoded bitstream matches)."""
        y_hat = self.quantize(frames)
        sizes = np.array([len(b) for b in self.compress(y_hat)], np.int64)
        return self.reconstruct(y_hat), sizes

    @classmethod
    def load(cls, path: Path) -> NeuralCodec:
        from dfc_ros import checkpoint

        cfg = checkpoint.load_meta(path).get("config", {})
        codec = cls(NeuralCodecSpec(cfg.get("channels", 32), cfg.get("latent", 32)))
        checkpoint.load(codec, path)
        return codec.eval()


# What the image-link robot (envs/image_link.py) is told about a neural-codec frame: the
# descriptor of the best JPEG setting it was trained on (scale 0.5, quality 70, 256 levels) —
# full gray levels and the highest fidelity class it knows.
NEURAL_DESCRIPTOR = (0.5, 0.7, 1.0)


@dataclass(frozen=True)
class NeuralSetting:
    """One trained codec as an image-link setting (``envs/image_link.py``)."""

    path: str  # checkpoint
    codec: NeuralCodec = field(compare=False, hash=False, repr=False, default=None)  # type: ignore[assignment]

    @classmethod
    def load(cls, path: str | Path) -> NeuralSetting:
        return cls(str(path), NeuralCodec.load(Path(path)))

    @property
    def name(self) -> str:
        return Path(self.path).name  # the checkpoint's name: neural_codec_lmbda<lambda>

    def descriptor(self) -> np.ndarray:
        return np.array(NEURAL_DESCRIPTOR, np.float32)

    def roundtrip(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.codec.roundtrip_batch(frames)


def _latent_size(n: int) -> int:
    for _ in range(4):
        n = (n + 1) // 2
    return n
