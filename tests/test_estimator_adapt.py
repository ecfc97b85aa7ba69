"""The Level B estimator adapted to one sender's traffic (train/estimator.py: ``adapt``), on
the shipped VQ-VAE, robust robot and general estimator with tiny sizes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from dfc_ros import checkpoint
from dfc_ros.agents.estimator import Estimator
from dfc_ros.agents.robot import Robot
from dfc_ros.codec.vqvae import VQVAE, load_vqvae
from dfc_ros.train import estimator

M = checkpoint.MODELS_DIR
pytestmark = pytest.mark.skipif(not checkpoint.exists(M / "estimator"), reason="shipped estimator missing")
TINY = dict(num_envs=4, chunk_steps=32, chunks=2, test_chunks=1, threads=1)


def _models() -> tuple[VQVAE, Robot]:
    return load_vqvae(M / "vqvae"), Robot.load(M / "robot_robust")


def test_sender_traffic_is_the_senders_codebook():
    """A static sender's traffic: every step a message of its codebook (the one-hot in the
    robot-side features), and episode starts where the episodes begin."""
    vq, robot = _models()
    cfg = estimator.AdaptConfig(static_bits=4, **TINY)
    x, y, s = estimator.collect_traffic(cfg, vq, robot, 2, seed=5, actions=False)
    assert x.shape[:3] == (2, 32, 4) and y.shape == (2, 32, 4, 4) and s.shape == (2, 32, 4)
    assert bool((s[:, 0] == 1).all())  # each sequence starts from a zero memory
    again = estimator.collect_traffic(cfg, vq, robot, 2, seed=5, actions=False)
    assert torch.equal(again[0], x) and torch.equal(again[1], y)  # seeded


def test_fit_lowers_the_mse_on_its_data():
    vq, robot = _models()
    cfg = estimator.AdaptConfig(static_bits=2, **TINY)
    spec = Estimator.load(M / "estimator").spec
    data = estimator.collect_traffic(cfg, vq, robot, 2, seed=7, actions=spec.actions)  # its input
    torch.manual_seed(0)
    est = Estimator(spec)  # untrained: a good trained one can get worse on 256 steps at this lr
    before = estimator.mse_on(est, *data)
    log = estimator.fit(est, data, data, epochs=6, lr=1e-3, desc="test")
    assert log[-1]["test_mse"] < before and not est.training


def test_adapt_writes_a_loadable_checkpoint_with_its_config(tmp_path: Path):
    out = tmp_path / "estimator_for_static3"
    metrics = estimator.adapt(estimator.AdaptConfig(static_bits=3, epochs=1, out=str(out), **TINY))
    assert {"test_state_mse", "test_state_mse_before", "train_seconds"} <= set(metrics)
    meta = checkpoint.load_meta(out)
    assert meta["config"]["static_bits"] == 3 and meta["config"]["init"] == str(M / "estimator")
    adapted, general = Estimator.load(out), Estimator.load(M / "estimator")
    assert adapted.spec == general.spec
    assert any(not torch.equal(a, b) for a, b in zip(adapted.state_dict().values(), general.state_dict().values()))
    assert estimator.adapted_path("dir/observer_B_beta0.001_robust").name == "estimator_for_observer_B_beta0.001_robust"
    assert estimator.adapted_path(static_bits=6, models_dir=tmp_path) == tmp_path / "estimator_for_static6"


@pytest.mark.parametrize("kw", [{}, {"static_bits": 2, "observer": "x"}, {"static_bits": 0}, {"static_bits": 7}])
def test_adapt_needs_exactly_one_sender(kw):
    with pytest.raises(ValueError):
        estimator.adapt(estimator.AdaptConfig(**kw))


def test_action_inputs_are_the_previous_action():
    """With ``actions`` the inputs gain a one-hot of the robot's previous action: none at an
    episode's first step, then the action the robot took the step before (the robot side knows
    what it did; the state of a step follows from the previous push)."""
    from dfc_ros.envs.system import RemoteSystem

    vq, robot = _models()
    cfg = estimator.AdaptConfig(static_bits=4, **TINY)
    x, _, s = estimator.collect_traffic(cfg, vq, robot, 1, seed=5, actions=True)
    plain, _, _ = estimator.collect_traffic(cfg, vq, robot, 1, seed=5, actions=False)
    assert x.shape[-1] == plain.shape[-1] + 3 and torch.equal(x[..., :-3], plain)
    onehot = x[0, :, :, -3:]
    assert bool((onehot.sum(-1) == 1).all())
    assert bool((onehot[s[0] == 1][:, 0] == 1).all())  # an episode's first step: no action yet
    # the same episodes again, recording the actions: step t's one-hot is action t-1
    system = RemoteSystem(4, 5, vq, robot, robot_greedy=True)
    actions = []
    for _ in range(32):
        system.observe()
        actions.append(system.transmit(torch.full((4,), 4).numpy()).action)
    later = s[0, 1:] == 0
    assert bool((onehot[1:].argmax(-1)[later] == torch.as_tensor(np.array(actions[:-1])).long()[later] + 1).all())
