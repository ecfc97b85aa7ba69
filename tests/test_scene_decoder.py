"""The scene decoder and its soft rasterizer, the decoder choice in checkpoints, and the Level A limit."""

import json

import numpy as np
import pytest
import torch

from dfc_ros import checkpoint, models_registry
from dfc_ros.codec import scene
from dfc_ros.codec.vqvae import VQVAE, load_vqvae, psnr
from dfc_ros.eval import oracle
from dfc_ros.sim.episodes import collect_random, upright_action
from dfc_ros.sim.render import DEFAULT_CAMERA, stack_observation
from dfc_ros.train.vqvae import StateHead, VQVAEConfig, observations, step_loss, train


def _frames(states: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(DEFAULT_CAMERA.render_batch(states)).float() / 255.0


def test_rasterizer_draws_what_the_camera_renders() -> None:
    """At the true state and a sharp edge the soft frames are the camera's up to a few boundary pixels."""
    states = collect_random(100, seed=5).state
    x = torch.tensor(states[:, 0], dtype=torch.float32)
    theta = torch.tensor(states[:, 2], dtype=torch.float32)
    geo = scene.Geometry()
    col0 = scene.window_origin(geo, x)
    zero = torch.zeros_like(x)
    win = scene.rasterize(geo, x, theta, zero, zero, col0, edge=0.05)
    full = scene.paste(geo, torch.stack([win, win], 1), torch.stack([col0, col0], 1))[:, 0]
    p = psnr(full, _frames(states))
    assert p.mean() > 40.0 and p.min() > 34.0
    # A wrong state is visibly wrong: the same check fails for a cart 3 cm off.
    col_off = scene.window_origin(geo, x + 0.03)
    off = scene.rasterize(geo, x + 0.03, theta, zero, zero, col_off, edge=0.05)
    full_off = scene.paste(geo, torch.stack([off, off], 1), torch.stack([col_off, col_off], 1))[:, 0]
    assert psnr(full_off, _frames(states)).mean() < 30.0


def test_window_mse_is_the_full_frames_mse() -> None:
    torch.manual_seed(0)
    dec = scene.SceneDecoder()
    z = torch.randn(5, 8, 8)
    win, col0 = dec.windows(dec.params(z))
    obs = torch.from_numpy(stack_observation(DEFAULT_CAMERA.render_batch(collect_random(5, seed=2).prev_state),
                                             DEFAULT_CAMERA.render_batch(collect_random(5, seed=2).state)))
    full = scene.paste(dec.geo, win, col0)
    want = (full - obs).square().flatten(1).mean(1)
    assert torch.allclose(scene.window_mse(dec.geo, win, col0, obs), want, rtol=1e-4, atol=1e-8)
    # Training's channels-last batches (stacked so directly): the same values, the same MSE.
    data = collect_random(5, seed=2)
    last = observations(data, np.arange(5), torch.channels_last)
    assert last.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(last, observations(data, np.arange(5))) and torch.equal(last, obs)
    assert torch.allclose(scene.window_mse(dec.geo, win, col0, last), want, rtol=1e-4, atol=1e-8)


def test_scene_vqvae_shapes_and_gradients() -> None:
    torch.manual_seed(0)
    vq = VQVAE("scene")
    obs = torch.rand(3, 2, 160, 360)
    z = vq.encode(obs)
    with torch.no_grad():
        out = vq.decode(z)
    assert out.shape == (3, 2, 160, 360) and 0.0 <= float(out.min()) and float(out.max()) <= 1.0
    p = vq.decoder.params(z)
    assert p.shape == (3, 2, 4) and bool((p[..., 2:] > 0).all())  # softnesses are positive
    win, col0 = vq.decoder.windows(p)
    scene.window_mse(vq.decoder.geo, win, col0, obs).mean().backward()
    assert vq.encoder.net[0].weight.grad is not None and float(vq.encoder.net[0].weight.grad.abs().sum()) > 0
    assert all(q.grad is not None for q in vq.decoder.net.parameters())
    with pytest.raises(ValueError, match="decoder must be one of"):
        VQVAE("deconv")


def test_shipped_checkpoint_decodes_as_pinned() -> None:
    """The shipped checkpoint names the scene decoder and gives these codeword indices and pixels
    (pinned from the code that made the set: a change to the encoder, the codebooks or the scene
    decoder shows here)."""
    torch.set_num_threads(1)
    path = models_registry.vqvae_path()
    assert checkpoint.load_meta(path)["config"]["decoder"] == "scene"
    vq = load_vqvae(path).eval()
    assert vq.decoder_kind == "scene"
    states = np.array([[0.0, 0, 0.0, 0], [1.5, 0, 0.1, 0], [-2.0, 0, -0.15, 0]])
    prev = states.copy()
    prev[:, 0] -= 0.02
    obs = torch.from_numpy(stack_observation(DEFAULT_CAMERA.render_batch(prev), DEFAULT_CAMERA.render_batch(states)))
    with torch.no_grad():
        z = vq.encode(obs)
        idx1, _ = vq.quantize(z, 1)
        idx6, zq6 = vq.quantize(z, 6)
        rec6 = vq.decode(zq6)
    assert idx1.tolist() == [[1, 0, 0, 1, 1, 0, 1, 0], [1, 0, 0, 1, 0, 1, 1, 1], [1, 0, 0, 0, 0, 0, 1, 1]]
    assert idx6.tolist() == [[14, 47, 53, 59, 27, 44, 13, 4], [17, 10, 61, 13, 22, 13, 59, 57],
                             [13, 6, 24, 16, 10, 10, 38, 13]]
    assert rec6.mean((1, 2, 3)).tolist() == pytest.approx([0.0190816, 0.0190308, 0.0190411], abs=1e-5)
    assert rec6[0, 1, 60:100:8, 176].tolist() == pytest.approx([0.005, 0.008, 0.012, 0.019, 0.028], abs=2e-3)


def test_a_checkpoint_naming_no_decoder_loads_as_conv(tmp_path) -> None:
    """Checkpoints from before the scene decoder name none in their config: they load as the conv
    decoder, every tensor as saved."""
    torch.manual_seed(0)
    vq = VQVAE()
    checkpoint.save(vq, tmp_path / "vq", {})
    assert "decoder" not in checkpoint.load_meta(tmp_path / "vq")["config"]
    loaded = load_vqvae(tmp_path / "vq")
    assert loaded.decoder_kind == "conv"
    for k, v in vq.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k


def test_scene_training_writes_a_loadable_scene_checkpoint(tmp_path) -> None:
    out = tmp_path / "vq"
    cfg = VQVAEConfig(n_transitions=100, test_transitions=16, steps=4, warmup_steps=2, batch_size=4,
                      kmeans_samples=64, kmeans_iters=2, decoder="scene", eval_every=2, eval_transitions=8,
                      eval_kmeans_samples=16, joint_levels=True, curve_out=str(tmp_path / "curve.json"), threads=1,
                      out=str(out))
    metrics = train(cfg)
    assert set(f"psnr_db_{b}bit" for b in range(1, 7)) <= set(metrics)
    vq = load_vqvae(out)
    assert vq.decoder_kind == "scene" and float(vq.decoder.edge) == pytest.approx(cfg.edge_end)
    curve = json.loads((tmp_path / "curve.json").read_text())["curve"]
    assert [p["step"] for p in curve] == [0, 2, 4]
    assert all(f"psnr_db_{b}bit" in p for p in curve for b in range(1, 7))
    assert json.loads(out.with_suffix(".json").read_text())["curve"] == curve


def test_state_all_levels_regresses_the_state_from_every_codebook() -> None:
    """``state_all_levels``: the state loss is the mean of the state head's losses on each of the
    six codebooks' features (not only the level the pair is decoded through), and its gradient
    reaches the encoder through each of them (straight-through)."""
    torch.manual_seed(0)
    data = collect_random(40, 3)
    obs = observations(data, np.arange(8))
    target = torch.randn(8, 4)
    model, head = VQVAE("scene"), StateHead()
    cfg = VQVAEConfig(decoder="scene", joint_levels=True, state_all_levels=True, state_weight=1.0)
    scene_target = torch.as_tensor(np.stack([data.prev_state[:8], data.state[:8]], 1)[..., [0, 2]], dtype=torch.float32)
    _, _, idx, z, state_loss = step_loss(model, head, obs, target, cfg, False, scene_target)
    assert idx.shape == (8, 6, 8) and state_loss is not None
    with torch.no_grad():
        per_level = [torch.nn.functional.mse_loss(head(cb.lookup(idx[:, b])), target)
                     for b, cb in enumerate(model.levels)]
    assert float(state_loss.detach()) == pytest.approx(float(torch.stack(per_level).mean()), rel=1e-5)
    assert len(set(round(float(v), 6) for v in per_level)) > 1  # the levels' features differ
    grads = torch.autograd.grad(state_loss, [*model.encoder.parameters()], allow_unused=True)
    assert any(g is not None and float(g.abs().sum()) > 0 for g in grads)
    picked = VQVAEConfig(decoder="scene", joint_levels=True, state_weight=1.0)
    torch.manual_seed(1)
    _, _, _, _, one = step_loss(model, head, obs, target, picked, False, scene_target)
    assert one is not None and float(one.detach()) != pytest.approx(float(state_loss.detach()))


def test_control_weight_adds_the_pd_push_cross_entropy_on_every_codebook() -> None:
    """``control_weight``: the state head's fifth output is trained by a binary cross-entropy to
    the PD law's push (the target's fifth column), on every codebook's features with
    ``state_all_levels`` (those up to ``control_max_bits`` bits); the state loss it reports stays
    the regression's; weight 0 leaves the loss as it was."""
    torch.manual_seed(0)
    data = collect_random(40, 3)
    obs = observations(data, np.arange(8))
    push = torch.as_tensor(upright_action(data.state[:8]), dtype=torch.float32)
    target = torch.cat([torch.randn(8, 4), push[:, None]], 1)
    model, head = VQVAE("scene"), StateHead(control=True)
    scene_target = torch.as_tensor(np.stack([data.prev_state[:8], data.state[:8]], 1)[..., [0, 2]], dtype=torch.float32)
    losses = {}
    for w in (0.0, 2.0):
        cfg = VQVAEConfig(decoder="scene", joint_levels=True, state_all_levels=True, state_weight=1.0,
                          control_weight=w)
        torch.manual_seed(1)  # the same pick of decoded levels
        loss, _, idx, _, state_loss = step_loss(model, head, obs, target, cfg, False, scene_target)
        losses[w] = (float(loss.detach()), float(state_loss.detach()), idx)
    with torch.no_grad():
        idx = losses[2.0][2]
        bce = torch.stack([torch.nn.functional.binary_cross_entropy_with_logits(head(cb.lookup(idx[:, b]))[:, 4], push)
                           for b, cb in enumerate(model.levels)]).mean()
    assert losses[2.0][1] == pytest.approx(losses[0.0][1])  # the regression part alone
    assert losses[2.0][0] - losses[0.0][0] == pytest.approx(2.0 * float(bce), rel=1e-4)
    # control_max_bits: the cross-entropy of the 1- and 2-bit codebooks' features only
    coarse = VQVAEConfig(decoder="scene", joint_levels=True, state_all_levels=True, state_weight=1.0,
                         control_weight=2.0, control_max_bits=2)
    torch.manual_seed(1)
    loss_coarse = float(step_loss(model, head, obs, target, coarse, False, scene_target)[0].detach())
    with torch.no_grad():
        bce2 = torch.stack([torch.nn.functional.binary_cross_entropy_with_logits(head(cb.lookup(idx[:, b]))[:, 4], push)
                            for b, cb in enumerate(model.levels[:2])]).mean()
    assert loss_coarse - losses[0.0][0] == pytest.approx(2.0 * float(bce2), rel=1e-4)
    assert float(bce2) != pytest.approx(float(bce))
    assert StateHead().net[-1].out_features == 4 and head.net[-1].out_features == 5


def test_oracle_quantizes_and_redraws() -> None:
    states = np.array([[0.3, 0.5, 0.05, -0.2], [-1.7, 0.0, -0.1, 0.3]])
    q1 = oracle.quantize_state(states, 1)  # 4 bits each: 16 cells
    assert np.all(np.abs(q1[:, 0] - states[:, 0]) <= 2 * oracle.X_RANGE / 16 / 2 + 1e-12)
    assert np.all(np.abs(q1[:, 2] - states[:, 2]) <= 2 * oracle.THETA_RANGE / 16 / 2 + 1e-12)
    assert np.all(q1[:, [1, 3]] == 0)
    prev = states.copy()
    prev[:, 0] -= 0.01
    p = np.stack([oracle.step_psnr(prev, states, v) for v in (1, 2, 6)])
    assert np.all(p[0] < p[1]) and np.all(p[1] < p[2])
    assert np.all(p[0] < 30) and np.all(p[2] > 60)


def test_upright_controller_keeps_the_pole_up() -> None:
    prev, cur = oracle.upright_episodes(2, seed=0, max_steps=500)
    assert len(cur) == 1000 and np.abs(cur[:, 2]).max() < oracle.THETA_RANGE
    assert np.all(prev[1:500] == cur[:499])


def test_reconstructions_figure(tmp_path) -> None:
    from dfc_ros.eval import reconstructions

    out = reconstructions.figure({"shipped": models_registry.vqvae_path()}, tmp_path,
                                 frames=reconstructions.FRAMES[1:2])
    table = json.loads((tmp_path / "reconstructions.json").read_text())["models"]["shipped"]["psnr_db"]
    assert (tmp_path / "reconstructions.png").stat().st_size > 10_000 and out["json"].endswith(".json")
    assert sorted(table) == [f"{b}bit" for b in range(1, 7)]
    assert all(15.0 < v < 40.0 for row in table.values() for v in row.values())


def test_report_draws_the_limit_from_its_file(tmp_path) -> None:
    from dfc_ros.eval import report

    assert report.load_limit(tmp_path / "absent.json") is None
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(report.ResultsError, match="not a Level A limit file"):
        report.load_limit(tmp_path / "bad.json")
    out = oracle.compute(oracle.OracleConfig(episodes=1, max_steps=20, out=str(tmp_path / "limit.json")))
    points = report.load_limit(tmp_path / "limit.json")
    assert points == [(float(r["bits_per_feature"]), r["psnr_db"]) for r in out["limit"]]
    assert [p[0] for p in points] == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
