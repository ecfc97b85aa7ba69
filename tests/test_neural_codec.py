"""The neural image codec (factorized-prior autoencoder + range coder): the bitstream decodes
to exactly the latents it coded, sizes follow the learnt density, and a few training steps
lower the rate-distortion loss."""

from __future__ import annotations

import numpy as np
import torch

from dfc_ros.codec.neural import SUPPORT_RADIUS, GDN, NeuralCodec, NeuralCodecSpec
from dfc_ros.envs.remote_pomdp import CameraCartPole


def _frames(n: int = 4) -> np.ndarray:
    return CameraCartPole(n, seed=7).frame.copy()


def test_bitstream_round_trip_is_lossless_on_the_latents() -> None:
    torch.manual_seed(0)
    codec = NeuralCodec().eval()
    frames = _frames()
    y_hat = codec.quantize(frames)
    assert y_hat.shape == (4, 32, 10, 23)
    assert y_hat.abs().max() <= SUPPORT_RADIUS and torch.equal(y_hat, y_hat.round())
    blobs = codec.compress(y_hat)
    assert torch.equal(codec.decompress(blobs), y_hat)
    decoded, sizes = codec.roundtrip_batch(frames)
    assert decoded.shape == frames.shape and decoded.dtype == np.uint8
    assert sizes.tolist() == [len(b) for b in blobs]
    assert np.array_equal(decoded, codec.reconstruct(codec.decompress(blobs)))


def test_sizes_follow_the_density() -> None:
    """The coder's output is within a few words of the model's information content."""
    torch.manual_seed(0)
    codec = NeuralCodec().eval()
    y_hat = codec.quantize(_frames(2))
    tables = codec.tables()
    n, m, h, w = y_hat.shape
    for k in range(n):
        idx = (y_hat[k].reshape(m, -1).numpy() + SUPPORT_RADIUS).astype(int)
        info_bits = -np.log2(np.take_along_axis(tables, idx, axis=1)).sum()
        size_bits = 8 * len(codec.compress(y_hat[k : k + 1])[0])
        assert info_bits <= size_bits + 1 and size_bits <= info_bits * 1.01 + 96


def test_gdn_inverts_its_normalisation() -> None:
    torch.manual_seed(0)
    fwd, inv = GDN(4), GDN(4, inverse=True)
    inv.load_state_dict(fwd.state_dict())
    x = torch.randn(2, 4, 5, 5)
    y = fwd(x)
    assert y.abs().max() < x.abs().max()  # divisive
    assert torch.allclose(inv(x) / x, x / y, atol=1e-5)  # the same norm, multiplied


def test_training_steps_lower_the_rate_distortion_loss() -> None:
    torch.manual_seed(0)
    codec = NeuralCodec(NeuralCodecSpec(channels=8, latent=8)).train()
    x = torch.from_numpy(_frames(4)).float().unsqueeze(1) / 255
    opt = torch.optim.Adam(codec.parameters(), lr=1e-3)
    losses = []
    for _ in range(30):
        recon, bpp = codec(x)
        loss = 0.01 * 255**2 * torch.mean((recon - x) ** 2) + bpp
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:5])


def test_train_command_writes_a_loadable_checkpoint(tmp_path) -> None:
    from dfc_ros.train import neural_codec

    cfg = neural_codec.NeuralCodecConfig(steps=3, n_frames=64, test_frames=4, batch_size=2, channels=8, latent=8,
                                         out=str(tmp_path / "codec"), threads=1)
    metrics = neural_codec.train(cfg)
    assert metrics["bytes_per_frame"] > 0 and 0 < metrics["psnr_db"] < 60
    codec = neural_codec.load(tmp_path / "codec")
    assert codec.spec.latent == 8
    decoded, sizes = codec.roundtrip_batch(_frames(2))
    assert decoded.shape == (2, 160, 360) and (sizes > 0).all()
