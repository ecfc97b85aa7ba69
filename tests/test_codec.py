"""Bit packing round trips, VQ-VAE shapes, and one training step lowering the loss."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dfc_ros import checkpoint
from dfc_ros.codec import wire
from dfc_ros.codec.vqvae import (
    VQVAE,
    blocks_fit,
    conv_transpose_by_blocks,
    fit_codebook,
    load_vqvae,
    perplexity,
    psnr,
)
from dfc_ros.envs.remote_pomdp import FeatureLink
from dfc_ros.sim.episodes import collect_random
from dfc_ros.train.vqvae import VQVAEConfig, observations, train


@given(st.integers(0, 6).flatmap(
    lambda b: st.tuples(st.just(b), st.lists(st.integers(0, max(0, 2**b - 1)), min_size=8, max_size=8))))
@settings(max_examples=300, deadline=None)
def test_pack_round_trip(case):
    bits, idx = case
    payload = wire.pack(np.array(idx), bits)
    assert len(payload) == bits
    if bits:
        assert wire.unpack(payload, bits).tolist() == idx
    else:
        assert payload == b""


@given(st.binary(max_size=10), st.integers(-3, 10))
@settings(max_examples=300, deadline=None)
def test_unpack_rejects_or_decodes_any_bytes(payload, bits):
    try:
        idx = wire.unpack(payload, bits)
    except wire.PayloadError:
        assert not (0 <= bits <= 6 and len(payload) == bits)
    else:
        assert 0 <= bits <= 6 and len(payload) == bits
        assert len(idx) == (8 if bits else 0) and (idx < 2**max(bits, 1)).all()


def test_pack_msb_first():
    assert wire.pack(np.array([1, 0, 0, 0, 0, 0, 0, 0]), 1) == bytes([0b10000000])
    assert wire.pack(np.array([63, 0, 0, 0, 0, 0, 0, 1]), 6)[0] == 0b11111100


def test_pack_rejects_out_of_range():
    with pytest.raises(wire.PayloadError):
        wire.pack(np.array([4] * 8), 2)
    with pytest.raises(wire.PayloadError):
        wire.pack(np.array([0] * 8), 7)


def test_vqvae_shapes_and_link():
    m = VQVAE().eval()
    obs = torch.rand(3, 2, 160, 360)
    z = m.encode(obs)
    assert z.shape == (3, 8, 8)
    assert m.decode(m.quantize(z, 6)[1]).shape == (3, 2, 160, 360)
    idx, zq = FeatureLink(m).quantize(z, torch.tensor([0, 1, 6]))
    assert (idx[0] == -1).all() and (zq[0] == 0).all()
    assert idx[1].max() < 2 and idx[2].max() < 64
    for b in range(1, 7):
        i = m.quantize(z, b)[0]
        assert i.max() < 2**b


def test_decoder_by_blocks_matches_the_transposed_conv() -> None:
    """The evaluation decoder (last transposed conv as blocks) gives the trained decoder's
    images, and the block form equals nn.ConvTranspose2d on every kernel/stride/padding it
    accepts (overhangs of 1 .. stride, odd and even sizes, with and without padding and bias)."""

    torch.manual_seed(0)
    vq = VQVAE()  # the conv decoder's block form (the shipped VQ-VAE has the scene decoder)
    zq = vq.codebook(6).lookup(torch.randint(0, 64, (7, 8), generator=torch.Generator().manual_seed(0)))
    with torch.no_grad():
        plain, blocks = torch.sigmoid(vq.decoder(zq)), vq.decode(zq)
    assert blocks.shape == plain.shape == (7, 2, 160, 360)
    assert (blocks - plain).abs().max() < 1e-5
    torch.manual_seed(1)
    for kernel, stride, padding in [((10, 11), (8, 9), 1), (4, 3, 0), (3, 2, 1), (6, 3, 2), ((5, 2), (3, 1), (0, 1)),
                                    (2, 1, 1)]:
        for bias in (True, False):
            layer = torch.nn.ConvTranspose2d(3, 4, kernel, stride=stride, padding=padding, bias=bias)
            x = torch.randn(2, 3, 5, 6)
            assert blocks_fit(layer)
            with torch.no_grad():
                assert torch.allclose(conv_transpose_by_blocks(x, layer), layer(x), atol=1e-5)
    for refused in (torch.nn.ConvTranspose2d(3, 4, 3, stride=3), torch.nn.ConvTranspose2d(3, 4, 7, stride=3),
                    torch.nn.ConvTranspose2d(3, 4, 3, stride=2, output_padding=1), torch.nn.Conv2d(3, 4, 3)):
        assert not blocks_fit(refused)


def test_training_step_lowers_loss():
    torch.manual_seed(0)
    data = collect_random(64, seed=0)
    m = VQVAE()
    opt = torch.optim.Adam(m.parameters(), 1e-3)
    obs = observations(data, np.arange(16))
    losses = []
    for _ in range(5):
        logits = m.decoder(m.encode(obs))
        loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, obs)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < losses[0]


def test_fit_codebook_kmeans():
    m = VQVAE()
    centres = torch.randn(4, 8) * 5
    pts = centres.repeat_interleave(50, 0) + 0.01 * torch.randn(200, 8)
    cb = m.codebook(2)
    fit_codebook(cb, pts, iters=20)
    assert perplexity(cb.indices(pts[None]).reshape(-1), 4) > 3.9


def test_vqvae_train_smoke(tmp_path):
    """Training runs and saves a loadable checkpoint in either memory layout of the convs; the
    layouts compute the same function (the first step's loss, before any update, agrees to
    float rounding)."""
    import json


    first_loss = {}
    for channels_last in (False, True):
        out = tmp_path / f"vq_{channels_last}"
        cfg = VQVAEConfig(n_transitions=200, test_transitions=32, steps=4, warmup_steps=2, batch_size=4,
                          kmeans_samples=64, kmeans_iters=2, channels_last=channels_last, out=str(out))
        metrics = train(cfg)
        assert set(f"psnr_db_{b}bit" for b in range(1, 7)) <= set(metrics)
        assert out.with_suffix(".safetensors").is_file()
        meta = json.loads(out.with_suffix(".json").read_text())
        assert meta["config"]["channels_last"] is channels_last
        first_loss[channels_last] = meta["log"][0]["loss"]
        checkpoint.load(VQVAE(), out)  # raises on a missing or mis-shaped tensor
    assert first_loss[True] == pytest.approx(first_loss[False], rel=1e-5)


def test_background_encoder_matches_the_encoder_on_a_batch() -> None:
    """The batched encoder that computes only where the frames differ from the background gives
    the dense encoder's features and the same codewords at every level, on the shipped VQ-VAE:
    a batch of camera episodes (cart and pole anywhere, the track's ends), the empty scene,
    pixels changed at the frame's corners (the padded path) and frames of noise; and it
    refuses frames of the wrong size."""
    from dfc_ros import models_registry
    from dfc_ros.codec.fast_encoder import BackgroundEncoder
    from dfc_ros.envs.remote_pomdp import CameraCartPole
    from dfc_ros.sim.render import DEFAULT_CAMERA

    vq = load_vqvae(models_registry.vqvae_path())
    vq.eval()
    background = DEFAULT_CAMERA.background()
    enc = BackgroundEncoder(vq.encoder, background)
    env = CameraCartPole(48, 5)
    rng = np.random.default_rng(0)
    env.state[:4, 0] = [-2.6, 2.6, -2.4, 2.4]
    env.state[4:8, 2] = [-0.5, 0.5, -0.3, 0.3]
    batches = []
    for _ in range(12):
        batches.append((env.prev_frame.copy(), env.frame.copy()))
        env.step(rng.integers(0, 2, env.n))
    empty = np.repeat(background[None], 3, 0)
    corners = empty.copy()
    corners[0, 0, 0], corners[1, -1, -1], corners[2, 80, 0] = 255, 7, 1
    noise = rng.integers(0, 256, (3, *background.shape), dtype=np.uint8)
    batches += [(empty, empty), (empty, corners), (corners, noise), (noise, noise[::-1].copy())]
    with torch.inference_mode():
        for prev, cur in batches:
            z_fast, z = enc.encode(prev, cur), vq.encode(torch.from_numpy(np.stack([prev, cur], 1)).float() / 255)
            assert torch.allclose(z_fast, z, atol=1e-4), (z_fast - z).abs().max()
            for bits in range(1, 7):
                assert torch.equal(vq.codebook(bits).indices(z_fast), vq.codebook(bits).indices(z))
    with pytest.raises(ValueError, match="frames must be"):
        enc.encode(empty[:, :100], empty[:, :100])
    assert not BackgroundEncoder.fits(vq.encoder, background[:, :100])
    assert FeatureLink(vq).encode_frames(*batches[0]).shape == (48, 8, 8)


def test_psnr_into_the_target_buffer_is_the_same_psnr() -> None:
    torch.manual_seed(0)
    recon, target = torch.rand(5, 2, 16, 24), torch.rand(5, 2, 16, 24)
    want = -10 * torch.log10((recon - target).pow(2).flatten(1).mean(1))
    assert torch.equal(psnr(recon, target), want)
    scratch = target.clone()
    assert torch.equal(psnr(recon, scratch, overwrite_target=True), want)
    assert not torch.equal(scratch, target)  # it did take the differences


def test_decoded_frames_cache_and_measured_episodes_keep_the_psnr() -> None:
    """The robot-side images from the message cache give the PSNR of decoding every message
    (a cache of size 0), coarse messages do repeat (cache hits), and leaving episodes out of
    the measurement changes nothing for the others (theirs is NaN), also when an episode left
    out at some steps is measured again (its image catches up with what arrived meanwhile)."""
    from dfc_ros import models_registry
    from dfc_ros.agents.robot import Robot
    from dfc_ros.envs.system import DecodedFrames, RemoteSystem

    vq = load_vqvae(models_registry.vqvae_path())
    robot = Robot.load(models_registry.robot_path("robust"))
    n = 6
    systems = [RemoteSystem(n, 3, vq, robot, reconstruct=True) for _ in range(4)]
    systems[0].decoded = DecodedFrames(vq, size=0)  # decodes every message
    measured = np.array([True, False, True, True, False, True])
    rng = np.random.default_rng(0)
    for _ in range(15):
        bits = rng.choice([0, 1, 1, 1, 2, 6], n)
        sampled = rng.random(n) < 0.3  # as psnr_every > 1 measures: some steps of each episode
        results = []
        for k, system in enumerate(systems):
            system.observe()
            if k == 0:  # what the camera saw this step (transmit then steps the env)
                camera = np.stack([system.env.prev_frame, system.env.frame], 1) / 255.0
            results.append(system.transmit(bits, measured={2: measured, 3: sampled}.get(k)))
        ref, cached, part, sample = results
        assert np.allclose(sample.psnr_db[sampled], ref.psnr_db[sampled], atol=1e-4)
        assert np.isnan(sample.psnr_db[~sampled]).all()
        live = ~ref.done  # an ended episode's image is reset after the measurement
        recon = systems[0].recon.numpy().astype(np.float64)[live]  # the definition, in numpy
        want = -10 * np.log10(((recon - camera[live]) ** 2).reshape(int(live.sum()), -1).mean(1))
        assert np.allclose(ref.psnr_db[live], want, atol=1e-3)
        assert np.allclose(cached.psnr_db, ref.psnr_db, atol=1e-4)
        assert np.allclose(part.psnr_db[measured], ref.psnr_db[measured], atol=1e-4)
        assert np.isnan(part.psnr_db[~measured]).all()
        assert (cached.action == ref.action).all()
    assert systems[1].decoded.hits > 0 and systems[0].decoded.hits == 0
    assert systems[2].decoded.hits + systems[2].decoded.misses < systems[1].decoded.hits + systems[1].decoded.misses


# -- the batch-1 encoder (codec/fast_encoder.py: StepEncoder, GridLayers) ---------------------

def test_step_encoder_matches_the_encoder() -> None:
    from dfc_ros.codec.fast_encoder import StepEncoder

    torch.manual_seed(0)
    vq = VQVAE()
    obs = torch.rand(1, 2, 160, 360)
    with torch.inference_mode():
        assert torch.allclose(StepEncoder(vq.encoder)(obs), vq.eval().encode(obs), atol=1e-5)


def test_grid_layers_match_the_modules() -> None:
    """The encoder tail as matmuls on (positions, channels) equals the conv modules on grids
    of any size, and refuses a layer it cannot run rather than computing something else."""
    from dfc_ros.codec.fast_encoder import GridLayers

    torch.manual_seed(0)
    tail = VQVAE().encoder.net[4:].eval()
    for h, w in ((2, 4), (3, 5), (1, 1)):
        x = torch.randn(1, 128, h, w)
        with torch.inference_mode():
            want = tail(x).flatten(2)[0].t()  # (positions, D)
            got = GridLayers(tail, h, w)(x.flatten(2)[0].t())
        assert got.shape == want.shape and torch.allclose(got, want, atol=1e-5), (h, w)
    with pytest.raises(ValueError, match="cannot run"):
        GridLayers(torch.nn.Sequential(torch.nn.Conv2d(4, 4, 3, stride=2, padding=1)), 2, 4)


def test_background_step_encoder_matches_the_encoder_on_camera_frames() -> None:
    """The first conv (and the second) computed only where the frame differs from the background
    gives the full encoder's features, and the same codewords at every level, on the shipped VQ-VAE: cart and
    pole anywhere (the track's ends, the frame's edges), and the empty scene."""
    from dfc_ros import models_registry
    from dfc_ros.codec.fast_encoder import StepEncoder
    from dfc_ros.sim.render import DEFAULT_CAMERA

    vq = load_vqvae(models_registry.vqvae_path())
    vq.eval()
    enc = StepEncoder(vq.encoder, DEFAULT_CAMERA.background())
    rng = np.random.default_rng(0)
    states = np.zeros((40, 4))
    states[:, 0] = rng.uniform(-2.6, 2.6, 40)
    states[:, 2] = rng.uniform(-0.5, 0.5, 40)
    states[:4, 0] = [-2.6, 2.6, -2.4, 2.4]
    frames = DEFAULT_CAMERA.render_batch(states)
    pairs = [(frames[i], frames[i + 1]) for i in range(0, 40, 2)] + [(frames[0], frames[0])]
    # consecutive steps (cart and pole move little: only part of the second conv is recomputed)
    steps = states[4:24].copy()
    steps[:, 0] += 0.02
    steps[:, 2] += 0.01
    moved = DEFAULT_CAMERA.render_batch(steps)
    pairs += [(frames[4 + i], moved[i]) for i in range(20)]
    with torch.inference_mode():
        for prev, cur in pairs + [(DEFAULT_CAMERA.background(), DEFAULT_CAMERA.background())]:
            obs = torch.from_numpy(np.stack([prev, cur])[None]).float() / 255
            z_fast, z = enc(obs, (prev, cur)), vq.encode(obs)
            assert torch.allclose(z_fast, z, atol=1e-4), (z_fast - z).abs().max()
            for bits in range(1, 7):
                assert torch.equal(vq.codebook(bits).indices(z_fast), vq.codebook(bits).indices(z))


def test_quantize_all_small_batch_path_gives_the_same_codewords() -> None:
    """The one-op path for a few rows (the observer node's what-ifs) and the per-codebook path
    pick the same indices and codewords at every level."""
    from dfc_ros.codec.vqvae import SMALL_BATCH

    torch.manual_seed(3)
    vq = VQVAE().eval()
    for n in (1, 3, SMALL_BATCH):
        z = torch.randn(n, 8, 8) * 0.3
        with torch.no_grad():
            idx, zq = vq._quantize_all_small(z)
            want_idx = torch.stack([cb.indices(z) for cb in vq.codebooks], 1)
            want_zq = torch.stack([cb.lookup(want_idx[:, i]) for i, cb in enumerate(vq.codebooks)], 1)
        assert torch.equal(idx, want_idx) and torch.equal(zq, want_zq)
        vq.codebook(1 + n % 6).embedding.mul_(1.5)  # its joint table is kept: a changed codebook renews it
