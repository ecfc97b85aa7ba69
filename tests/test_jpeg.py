"""The JPEG baseline: codec round trips, the robot-side JPEG link, the jpeg robot variant, its
evaluation and the `dfc eval --jpeg` command line."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from conftest import invoke_dfc

from dfc_ros import checkpoint
from dfc_ros.agents.robot import Robot, RobotSpec, input_dim
from dfc_ros.codec import jpeg
from dfc_ros.codec.vqvae import VQVAE
from dfc_ros.envs.image_link import ImageLink
from dfc_ros.envs.remote_pomdp import CameraCartPole


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    return CameraCartPole(6, seed=3).frame.copy()


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean(((a.astype(np.float64) - b) / 255.0) ** 2)
    return float(-10 * np.log10(max(mse, 1e-10)))


def test_roundtrip_sizes_are_the_encoded_bytes(frames: np.ndarray) -> None:
    for setting in jpeg.GRID:
        data = jpeg.encode(frames[0], setting)
        assert data[:2] == b"\xff\xd8" and data[-2:] == b"\xff\xd9"  # a complete JPEG stream
        # An independent decoder reads it, at the reduced size.
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        assert img.shape == (round(160 * setting.scale), round(360 * setting.scale))
        back = jpeg.decode(data, frames[0].shape)
        assert back.shape == frames[0].shape and back.dtype == np.uint8
    decoded, sizes = jpeg.roundtrip_batch(frames, [jpeg.JpegSetting(0.5, 30, 256)] * len(frames))
    assert [len(jpeg.encode(f, jpeg.JpegSetting(0.5, 30, 256))) for f in frames] == sizes.tolist()
    assert decoded.shape == frames.shape


def test_quality_and_scale_trade_bytes_for_fidelity(frames: np.ndarray) -> None:
    f = frames[0]

    def measure(s: jpeg.JpegSetting) -> tuple[int, float]:
        data = jpeg.encode(f, s)
        return len(data), _psnr(jpeg.decode(data, f.shape), f)

    big, small = measure(jpeg.JpegSetting(1.0, 90, 256)), measure(jpeg.JpegSetting(0.125, 10, 256))
    assert big[0] > 2 * small[0] and big[1] > small[1] + 5
    assert big[1] > 35  # near lossless at full size, quality 90


def test_gray_levels_keep_black_and_white(frames: np.ndarray) -> None:
    f = frames[0]
    for levels in (2, 4, 16):
        q = jpeg._posterize(f, levels)
        assert len(np.unique(q)) <= levels
        assert q[f == 0].max() == 0 and q[f == 255].min() == 255


def test_bad_input_is_rejected(frames: np.ndarray) -> None:
    for bad in ({"scale": 0.0}, {"scale": 1.5}, {"quality": 0}, {"quality": 101}, {"gray_levels": 1}):
        with pytest.raises(ValueError):
            jpeg.JpegSetting(**bad)
    with pytest.raises(ValueError, match="uint8"):
        jpeg.encode(frames[0].astype(np.float32), jpeg.JpegSetting())
    with pytest.raises(ValueError, match="decodable"):
        jpeg.decode(b"not a jpeg", (160, 360))


def test_link_stacks_the_last_decoded_frame(frames: np.ndarray) -> None:
    torch.manual_seed(0)
    vq = VQVAE()
    n = len(frames)
    link = ImageLink(vq, n, 160, 360)
    settings = [jpeg.GRID[i] for i in range(n)]
    first = np.ones(n, bool)
    x0 = link.receive(frames, first, settings)
    assert x0.shape == (n, input_dim("jpeg"))
    assert (link.sizes > 0).all()
    last = link.last.copy()
    # At the first step the pair is the decoded frame doubled; later the previous decoded one.
    pair = torch.from_numpy(np.stack([last, last], 1)).float() / 255
    assert torch.allclose(x0[:, :64], vq.encode(pair).reshape(n, -1), atol=1e-5)
    shifted = np.roll(frames, 1, axis=0)
    peek = link.receive(shifted, ~first, settings, commit=False)
    assert np.array_equal(link.last, last)  # a look ahead leaves the robot's memory alone
    x1 = link.receive(shifted, ~first, settings)
    assert torch.equal(peek, x1)
    pair = torch.from_numpy(np.stack([last, link.last], 1)).float() / 255
    assert torch.allclose(x1[:, :64], vq.encode(pair).reshape(n, -1), atol=1e-5)
    assert torch.allclose(x1[:, 64:], torch.from_numpy(np.stack([s.descriptor() for s in settings])))


def test_link_silence_holds_what_was_perceived(frames: np.ndarray) -> None:
    """A skipped step (setting None) costs 0 bytes and repeats the held features with an
    all-zero descriptor; the next frame is stacked with the last one that arrived; before
    anything arrives in an episode the held features are zeros."""
    torch.manual_seed(0)
    vq = VQVAE()
    n = len(frames)
    link = ImageLink(vq, n, 160, 360)
    setting = jpeg.DYNAMIC_PALETTE[1]
    first = np.ones(n, bool)
    x0 = link.receive(frames, first, [setting] * n)
    got = link.last.copy()
    skip = [None if i % 2 else setting for i in range(n)]
    shifted = np.roll(frames, 1, axis=0)
    x1 = link.receive(shifted, ~first, skip)
    odd = np.arange(n) % 2 == 1
    assert (link.sizes[odd] == 0).all() and (link.sizes[~odd] > 0).all()
    assert torch.equal(x1[odd, :64], x0[odd, :64]) and not x1[odd, 64:].any()
    assert np.array_equal(link.last[odd], got[odd])
    x2 = link.receive(frames, ~first, [setting] * n)
    pair = torch.from_numpy(np.stack([got[odd], link.last[odd]], 1)).float() / 255
    assert torch.allclose(x2[odd, :64], vq.encode(pair).reshape(-1, 64), atol=1e-5)
    # a new episode that starts in silence: zeros, and its first frame is doubled when it comes
    x3 = link.receive(frames, first, [None] * n)
    assert not x3.any()
    x4 = link.receive(shifted, ~first, [setting] * n)
    pair = torch.from_numpy(np.stack([link.last, link.last], 1)).float() / 255
    assert torch.allclose(x4[:, :64], vq.encode(pair).reshape(n, -1), atol=1e-5)


def test_jpeg_remote_system_prices_real_bytes(tmp_path: Path) -> None:
    """Over the JPEG link level v sends DYNAMIC_PALETTE[v-1] (its real size), 0 sends nothing;
    a static level through `evaluate` matches the grid evaluation of the same setting."""
    from dfc_ros.envs.system import ImageRemoteSystem
    from dfc_ros.eval.evaluate import EvalConfig, evaluate
    from dfc_ros.eval.image_codecs import ImageEvalConfig, evaluate_image_codec

    torch.manual_seed(0)
    vq = VQVAE()
    robot = Robot(RobotSpec("jpeg"))
    with pytest.raises(ValueError, match="'jpeg' robot"):
        ImageRemoteSystem(2, 0, vq, Robot(RobotSpec("robust")))
    system = ImageRemoteSystem(3, 0, vq, robot)
    system.observe()
    frames = system.env.frame.copy()
    res = system.transmit(np.array([0, 1, 6]))
    sizes = [len(jpeg.encode(frames[i], jpeg.DYNAMIC_PALETTE[v - 1])) for i, v in ((1, 1), (2, 6))]
    assert res.payload_bytes.tolist() == [0.0, *sizes] and res.state_mse is None and res.psnr_db.shape == (3,)
    checkpoint.save(vq, tmp_path / "vqvae", {})
    checkpoint.save(robot, tmp_path / "robot_jpeg", robot.spec)
    common = dict(episodes=3, seed=5, robot=str(tmp_path / "robot_jpeg"), vqvae=str(tmp_path / "vqvae"), threads=1)
    st = jpeg.DYNAMIC_PALETTE[2]
    static = evaluate(EvalConfig(static_bits=3, estimator="", **common))
    grid = evaluate_image_codec(ImageEvalConfig(st.scale, st.quality, st.gray_levels, **common))
    for key in ("mean_episode_length", "bytes_per_step", "avg_bits_per_feature", "rmsd_angle"):
        assert static[key] == pytest.approx(grid[key], rel=1e-6), key
    assert static["psnr_db"] == pytest.approx(grid["psnr_db"], rel=1e-5)


def test_jpeg_robot_trains_and_evaluates(tmp_path: Path) -> None:
    from dfc_ros.eval.image_codecs import ImageEvalConfig, evaluate_image_codec
    from dfc_ros.train import robot as robot_train
    from dfc_ros.train.ppo import PPOConfig

    torch.manual_seed(0)
    checkpoint.save(VQVAE(), tmp_path / "vqvae", {})
    metrics = robot_train.train(robot_train.RobotConfig(
        variant="jpeg", total_steps=4 * 16, vqvae=str(tmp_path / "vqvae"), out=str(tmp_path / "robot_jpeg"),
        threads=1, ppo=PPOConfig(num_envs=4, num_steps=16)))
    assert metrics["train_seconds"] > 0
    robot = Robot.load(tmp_path / "robot_jpeg")
    assert robot.spec.variant == "jpeg" and robot.net.trunk.in_dim == input_dim("jpeg")
    cfg = ImageEvalConfig(0.25, 30, 256, episodes=3, seed=5, robot=str(tmp_path / "robot_jpeg"),
                         vqvae=str(tmp_path / "vqvae"), threads=1)
    r = evaluate_image_codec(cfg)
    assert r["scheme"] == "jpeg" and r["setting"] == "jpeg_s0.25_q30_g256" and r["episodes"] == 3
    assert 1 <= r["mean_episode_length"] <= 500
    # The bytes are those of this setting's JPEGs of these episodes' frames (hundreds of bytes).
    assert 200 < r["bytes_per_step"] < 2000
    assert r["avg_bits_per_step"] == pytest.approx(8 * r["bytes_per_step"])
    assert r["avg_bits_per_feature"] == pytest.approx(r["avg_bits_per_step"] / 8)
    assert 15 < r["psnr_db"] < 40
    assert evaluate_image_codec(cfg)["mean_episode_length"] == r["mean_episode_length"]  # seeded
    # A VQ robot cannot drive the JPEG link.
    checkpoint.save(Robot(RobotSpec("robust")), tmp_path / "robot_robust", RobotSpec("robust"))
    with pytest.raises(ValueError, match="'jpeg' one"):
        evaluate_image_codec(ImageEvalConfig(episodes=1, robot=str(tmp_path / "robot_robust"),
                                             vqvae=str(tmp_path / "vqvae")))


@pytest.mark.parametrize("spec, needle", [("0.25,30", "SCALE,QUALITY,GRAY_LEVELS"),
                                          ("2,30,256", "scale must be in (0, 1]"),
                                          ("0.25,x,256", "SCALE,QUALITY,GRAY_LEVELS")])
def test_cli_rejects_bad_jpeg_settings(spec: str, needle: str) -> None:
    code, out = invoke_dfc(["eval", "--jpeg", spec, "--episodes", "1"])
    assert code == 2
    assert needle in " ".join(out.split()), out
    assert "Traceback" not in out


def test_nodes_refuse_image_link_models(tmp_path: Path) -> None:
    """The ROS nodes carry VQ messages: a JPEG robot or a dynamic-JPEG observer is refused with
    a reason at load time, not run on the wrong link."""
    from dfc_ros.agents.observer import Observer, ObserverSpec
    from dfc_ros.nodes import cores

    vq, robot = VQVAE(), Robot(RobotSpec("jpeg"))
    obs = Observer(ObserverSpec("C", 0.001, "jpeg_dynamic"))
    checkpoint.save(vq, tmp_path / "vqvae", {})
    checkpoint.save(robot, tmp_path / "robot_jpeg", robot.spec)
    checkpoint.save(obs, tmp_path / "observer", obs.spec)
    with pytest.raises(checkpoint.CheckpointError, match="'jpeg' robot"):
        cores.load_robot_models(tmp_path / "vqvae", tmp_path / "robot_jpeg")
    with pytest.raises(checkpoint.CheckpointError, match="'jpeg_dynamic' robot"):
        cores.load_observer_models("C", 0.001, "robust", tmp_path / "vqvae", tmp_path / "observer", -1)
