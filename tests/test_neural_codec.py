"""The neural image codec (factorized-prior autoencoder + range coder): the bitstream decodes
to exactly the latents it coded, sizes follow the learnt density, and a few training steps
lower the rate-distortion loss."""

from __future__ import annotations

import numpy as np
import torch

from dfc_ros.codec.neural import GDN, SUPPORT_RADIUS, NeuralCodec, NeuralCodecSpec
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
    codec = NeuralCodec.load(tmp_path / "codec")
    assert codec.spec.latent == 8
    decoded, sizes = codec.roundtrip_batch(_frames(2))
    assert decoded.shape == (2, 160, 360) and (sizes > 0).all()


def test_neural_codec_robot_fine_tunes_and_evaluates(tmp_path) -> None:
    """The neural-codec baseline end to end on tiny models: a JPEG robot fine-tuned on a neural
    codec's reconstructions (``init``), then evaluated on that codec's real bitstream sizes."""
    import pytest

    from dfc_ros import checkpoint
    from dfc_ros.agents.robot import Robot, RobotSpec
    from dfc_ros.codec.neural import NeuralSetting
    from dfc_ros.codec.vqvae import VQVAE
    from dfc_ros.eval.image_codecs import ImageEvalConfig, evaluate_image_codec
    from dfc_ros.train import robot as robot_train
    from dfc_ros.train.ppo import PPOConfig

    torch.manual_seed(0)
    checkpoint.save(VQVAE(), tmp_path / "vqvae", {})
    checkpoint.save(NeuralCodec(NeuralCodecSpec(8, 8)), tmp_path / "codec", {"channels": 8, "latent": 8})
    start = Robot(RobotSpec("jpeg"))
    checkpoint.save(start, tmp_path / "robot_jpeg", start.spec)
    ppo = PPOConfig(num_envs=2, num_steps=8)
    common = dict(variant="jpeg", total_steps=2 * 8, vqvae=str(tmp_path / "vqvae"), threads=1, ppo=ppo,
                  neural_codecs=str(tmp_path / "codec"))
    robot_train.train(robot_train.RobotConfig(**common, init=str(tmp_path / "robot_jpeg"),
                                              out=str(tmp_path / "robot_neural")))
    tuned = Robot.load(tmp_path / "robot_neural")
    assert checkpoint.load_meta(tmp_path / "robot_neural")["config"]["init"] == str(tmp_path / "robot_jpeg")
    changed = [not torch.equal(a, b) for a, b in zip(start.state_dict().values(), tuned.state_dict().values())]
    assert any(changed)  # it trained from the JPEG robot's weights
    with pytest.raises(ValueError, match="not a"):  # a warm start must be the same kind of robot
        checkpoint.save(Robot(RobotSpec("robust")), tmp_path / "robot_robust", RobotSpec("robust"))
        robot_train.train(robot_train.RobotConfig(**common, init=str(tmp_path / "robot_robust"),
                                                  out=str(tmp_path / "bad")))
    r = evaluate_image_codec(ImageEvalConfig(neural_codec=str(tmp_path / "codec"), episodes=2, seed=5,
                                             robot=str(tmp_path / "robot_neural"), vqvae=str(tmp_path / "vqvae"),
                                             threads=1))
    assert r["scheme"] == "neural-codec" and r["setting"] == "codec"
    setting = NeuralSetting.load(tmp_path / "codec")
    frames = CameraCartPole(2, seed=5).frame.copy()
    _, sizes = setting.roundtrip(frames)
    assert r["bytes_per_step"] > 0 and sizes.min() > 0
    assert 1 <= r["mean_episode_length"] <= 500 and 0 < r["psnr_db"] < 60
