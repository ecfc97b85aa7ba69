"""The value-of-information baseline (no learning): its robot replica stays in step with the
real robot, and its one threshold spans silence to always-6-bit."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dfc_ros.agents.observer import VoIObserver
from dfc_ros.agents.robot import Robot, RobotSpec
from dfc_ros.codec.vqvae import VQVAE
from dfc_ros.envs.system import RemoteSystem


def _run(threshold: float, steps: int = 25, n: int = 4):
    torch.manual_seed(0)
    robot = Robot(RobotSpec("robust"))
    system = RemoteSystem(n, seed=2, vqvae=VQVAE(), robot=robot)
    mean, std = system.link.feature_stats(n=64)
    robot.net.trunk.set_input_norm(mean, std * 0.01)  # an untrained robot that reacts to its messages
    voi = VoIObserver(robot, system.link, n, threshold)
    chosen = []
    for _ in range(steps):
        bits = voi.choose(system.observe())
        res = system.transmit(bits)
        if res.done.any():
            voi.reset(torch.as_tensor(res.done))
        chosen.append(bits)
        # The replica saw exactly what the robot received and is reset with it.
        assert torch.allclose(voi.replica.runtime.state[0], system.robot.state[0], atol=1e-6)
        assert torch.equal(voi.replica.runtime.receiver.held, system.robot.receiver.held)
    return np.array(chosen)


def test_voi_threshold_spans_silence_to_full():
    assert (_run(1.0) == 0).all()  # any message is "close enough" to the 6-bit one: silence
    full = _run(0.0)
    assert (full == 6).mean() > 0.9  # only exact ties choose less
    mid = _run(0.001)  # this untrained robot's P(right) moves by ~1e-3 with its messages
    assert 0 < mid.mean() < 6 and len(np.unique(mid)) > 1


def test_voi_rejects_bad_threshold():
    robot = Robot(RobotSpec("robust"))
    system = RemoteSystem(1, seed=0, vqvae=VQVAE(), robot=robot)
    with pytest.raises(ValueError):
        VoIObserver(robot, system.link, 1, 1.5)


def test_replica_observer_sees_what_its_messages_would_do(tmp_path) -> None:
    """An observer trained with a robot replica: its extra input is the replica's what-if
    prediction, the replica follows the real robot, it needs a replica to run, and it
    round-trips through a checkpoint (and trains) with it."""
    from dfc_ros import checkpoint
    from dfc_ros.agents.observer import (
        INPUT_DIM,
        Observer,
        ObserverRuntime,
        ObserverSpec,
        RobotReplica,
        input_dim,
        what_if_features,
    )

    torch.manual_seed(0)
    n = 4
    robot = Robot(RobotSpec("robust"))
    system = RemoteSystem(n, seed=2, vqvae=VQVAE(), robot=robot)
    mean, std = system.link.feature_stats(n=64)
    robot.net.trunk.set_input_norm(mean, std * 0.01)
    observer = Observer(ObserverSpec("C", 0.1, replica=True))
    assert observer.net.trunk.in_dim == input_dim(True) == INPUT_DIM + 7
    with pytest.raises(ValueError, match="replica"):
        ObserverRuntime(observer, n)
    replica = RobotReplica(robot, system.link, n)
    rt = ObserverRuntime(observer, n, replica=replica)
    for _ in range(12):
        z = system.observe()
        p_right = replica.predict(z)
        feats = what_if_features(p_right)
        assert feats.shape == (n, 7) and torch.equal(feats[:, 6], p_right[6])
        assert torch.allclose(feats[:, :6], (p_right[:6] - p_right[6]).abs().T)
        bits = rt.choose(z)  # predicts again (same state) and commits the choice
        res = system.transmit(bits)
        # The replica's P(right) for the level sent is what the real robot then did.
        np.testing.assert_allclose(p_right[torch.as_tensor(bits), torch.arange(n)].numpy(), res.prob_right, atol=1e-6)
        if res.done.any():
            rt.reset(torch.as_tensor(res.done))
        assert torch.allclose(replica.runtime.state[0], system.robot.state[0], atol=1e-6)
    checkpoint.save(observer, tmp_path / "obs", ObserverSpec("C", 0.1, replica=True))
    assert Observer.load(tmp_path / "obs").spec.replica


def test_paper_robot_channel_uses_its_codebook() -> None:
    """The paper's static baseline with a robot per codebook: a paper-variant training channel
    sends every message with ``paper_bits``; the robust one ignores it."""
    import numpy as np
    import pytest

    from dfc_ros.train.robot import Channel, default_path

    rng = np.random.default_rng(0)
    first = np.zeros(16, bool)
    assert Channel("paper", 16, 0.7, rng, paper_bits=2).bits(first).tolist() == [2] * 16
    assert Channel("paper", 16, 0.7, rng).bits(first).tolist() == [6] * 16
    assert default_path("paper", 2).name == "robot_paper2bit" and default_path("paper").name == "robot_paper"
    with pytest.raises(ValueError, match="paper_bits"):
        Channel("paper", 4, 0.7, rng, paper_bits=7)


def test_distortion_observer_knows_what_the_robot_holds(tmp_path) -> None:
    """An observer with distortion inputs: its held copy is exactly the robot side's held
    features, its what-if latent PSNRs are the distortions of each possible message, the rule
    on them spans silence to 6 bits with its one knob, and the observer needs the copy to run
    and round-trips through a checkpoint with it."""
    from dfc_ros import checkpoint
    from dfc_ros.agents.observer import (
        INPUT_DIM,
        HeldCopy,
        Observer,
        ObserverRuntime,
        ObserverSpec,
        distortion_choice,
        distortion_features,
        input_dim,
    )

    torch.manual_seed(0)
    n = 4
    vq = VQVAE()
    system = RemoteSystem(n, seed=2, vqvae=vq, robot=Robot(RobotSpec("robust")))
    observer = Observer(ObserverSpec("A", 1.0, distortion=True))
    assert observer.net.trunk.in_dim == input_dim(False, True) == INPUT_DIM + 7
    assert input_dim(True, True) == INPUT_DIM + 14
    with pytest.raises(ValueError, match="distortion"):
        ObserverRuntime(observer, n)
    held = HeldCopy(vq, n)
    rt = ObserverRuntime(observer, n, greedy=False, held=held)
    chosen = []
    for _ in range(30):
        z = system.observe()
        latent_psnr = held.predict(z)
        _, zq6 = system.link.quantize(z, torch.full((n,), 6))
        mse6 = (zq6 - z.reshape(n, -1)).pow(2).mean(1)
        torch.testing.assert_close(latent_psnr[6], -10 * torch.log10(mse6))
        mse0 = (system.robot.receiver.held - z.reshape(n, -1)).pow(2).mean(1)
        torch.testing.assert_close(latent_psnr[0], -10 * torch.log10(mse0.clamp_min(1e-8)))
        feats = distortion_features(latent_psnr)
        assert feats.shape == (n, 7)
        assert (distortion_choice(latent_psnr, 1e6) == 0).all()  # bits too dear: silence
        best = distortion_choice(latent_psnr, 0.0)
        assert torch.equal(best, latent_psnr.argmax(0))
        bits = rt.choose(z)  # the sampled policy: a mix of levels
        chosen.extend(bits.tolist())
        res = system.transmit(bits)
        if res.done.any():
            rt.reset(torch.as_tensor(res.done))
        assert torch.equal(held.held, system.robot.receiver.held)
    assert 0 in chosen and len(set(chosen)) > 2
    checkpoint.save(observer, tmp_path / "obs", ObserverSpec("A", 1.0, distortion=True))
    loaded = Observer.load(tmp_path / "obs")
    assert loaded.spec.distortion and not loaded.spec.replica


def test_distortion_rule_baseline_on_the_shipped_models():
    """The distortion rule (no learning) through ``evaluate``: its one knob spans silence to
    6 bits, and at lambda 2 it reconstructs far better than 1 bit every step with under 3 bits
    per feature on average (it sends fine messages when the scene has moved)."""
    from dfc_ros import checkpoint
    from dfc_ros.agents.observer import DistortionRule
    from dfc_ros.eval.evaluate import EvalConfig, evaluate

    if not checkpoint.exists(checkpoint.MODELS_DIR / "robot_robust"):
        pytest.skip("shipped models missing")
    with pytest.raises(ValueError, match="lambda"):
        DistortionRule(VQVAE(), 1, -0.5)
    common = dict(episodes=4, seed=10_000, estimator="")
    rule = evaluate(EvalConfig(distortion_lambda=2.0, **common))
    one_bit = evaluate(EvalConfig(static_bits=1, **common))
    hist = rule["level_histogram"]
    assert hist[0] > 0.3 and sum(hist[4:]) > 0.05 and rule["avg_bits_per_feature"] < 3.0, rule
    assert rule["psnr_db"] > one_bit["psnr_db"] + 2.0
    silent = evaluate(EvalConfig(distortion_lambda=1e6, **dict(common, episodes=1)))
    assert silent["avg_bits_per_feature"] == 0.0


def test_estimate_observer_knows_the_robot_sides_estimate(tmp_path) -> None:
    """An observer with estimate inputs: its estimator copy gives exactly the robot side's Level
    B estimate after the message it sends, its what-if distances are to the reference estimate
    of 6-bit messages, the rule on them spans silence to 6 bits and keeps to the VoI
    constraint, and the observer needs the copy and finds its estimators through its checkpoint."""
    from dfc_ros import checkpoint
    from dfc_ros.agents.estimator import Estimator, EstimatorSpec
    from dfc_ros.agents.observer import (
        INPUT_DIM,
        EstimateCopy,
        EstimatorCopy,
        Observer,
        ObserverRuntime,
        ObserverSpec,
        estimate_choice,
        estimate_features,
        input_dim,
    )

    torch.manual_seed(0)
    n = 4
    vq = VQVAE()
    receiver_est = Estimator(EstimatorSpec(actions=True)).eval()
    reference_est = Estimator(EstimatorSpec(actions=True)).eval()
    system = RemoteSystem(n, seed=2, vqvae=vq, robot=Robot(RobotSpec("robust")), estimator=receiver_est)
    observer = Observer(ObserverSpec("B", 1e-4, estimate=True))
    assert observer.net.trunk.in_dim == input_dim(False, False, True) == INPUT_DIM + 14
    with pytest.raises(ValueError, match="estimate"):
        ObserverRuntime(observer, n)
    copy = EstimateCopy(receiver_est, reference_est, system.link, n)
    rt = ObserverRuntime(observer, n, greedy=False, estimate=copy)
    reference = EstimatorCopy(reference_est, system.link, n)  # fed 6 bits every step
    chosen = []
    for _ in range(40):
        z = system.observe()
        what_if = copy.copy.predict(z, torch.arange(7))  # (7, N, 4) robot-side estimate after each message
        distance = copy.predict(z)
        target = reference.predict(z, torch.arange(7))[6]
        torch.testing.assert_close(distance, (what_if - target).pow(2).mean(2))
        pick = estimate_choice(distance, 1e-4)
        feats = estimate_features(distance, pick)
        assert feats.shape == (n, 14) and torch.equal(feats[:, 7:].argmax(1), pick)
        assert (estimate_choice(distance, 1e6) == 0).all()  # bits too dear: silence
        assert torch.equal(estimate_choice(distance, 0.0), distance.argmin(0))
        p_right = torch.zeros(7, n)
        p_right[:6] = 0.9  # every cheaper message would change the action: only 6 bits is allowed
        assert (estimate_choice(distance, 1e6, p_right, threshold=0.3) == 6).all()
        bits = rt.choose(z)  # the sampled policy: a mix of levels
        reference.commit(torch.full((n,), 6))
        chosen.extend(bits.tolist())
        res = system.transmit(bits)
        sent = what_if[torch.as_tensor(bits), torch.arange(n)]
        np.testing.assert_allclose(((sent.numpy() - res.state) ** 2).mean(1), res.state_mse, rtol=1e-4, atol=1e-7)
        rt.robot_acted(res.action)
        reference.acted(res.action)
        if res.done.any():
            rt.reset(torch.as_tensor(res.done))
            reference.reset(torch.as_tensor(res.done))
        assert torch.equal(copy.copy.receiver.held, system.robot.receiver.held)
    assert 0 in chosen and len(set(chosen)) > 2
    checkpoint.save(receiver_est, tmp_path / "estimator", {"actions": True})
    checkpoint.save(reference_est, tmp_path / "estimator_for_static6", {"actions": True})
    # The config's paths are elsewhere (another machine's run): found beside the observer by name.
    checkpoint.save(observer, tmp_path / "obs", {"level": "B", "estimate": True, "estimator": "/elsewhere/estimator",
                                                 "reference_estimator": "/elsewhere/estimator_for_static6"})
    loaded = Observer.load(tmp_path / "obs")
    assert loaded.spec.estimate and not loaded.spec.replica and not loaded.spec.distortion
    assert loaded.spec.rule_lambda == 0.0 and loaded.spec.rule_threshold == 1.0  # no beta, no threshold in that config
    found = EstimateCopy.for_observer(tmp_path / "obs", system.link, n)
    assert found.copy.estimator.spec.actions and found.reference.estimator.spec.actions
    # The config's path holds another run's estimator too (a user's run under logs/ beside a
    # shipped observer): the one beside the observer is its own.
    other = Estimator(EstimatorSpec(actions=True))
    checkpoint.save(other, tmp_path / "other" / "estimator", {"actions": True})
    checkpoint.save(observer, tmp_path / "obs2", {"level": "B", "estimate": True,
                                                  "estimator": str(tmp_path / "other" / "estimator"),
                                                  "reference_estimator": "/elsewhere/estimator_for_static6"})
    own = EstimateCopy.for_observer(tmp_path / "obs2", system.link, n).copy.estimator.state_dict()
    assert all(torch.equal(v, receiver_est.state_dict()[k]) for k, v in own.items())
    assert not all(torch.equal(v, other.state_dict()[k]) for k, v in own.items())
    checkpoint.save(observer, tmp_path / "lost", {"level": "B", "estimate": True, "estimator": "/elsewhere/x"})
    with pytest.raises(checkpoint.CheckpointError, match="missing"):
        EstimateCopy.for_observer(tmp_path / "lost", system.link, n)


def test_replica_one_episode_path_gives_the_general_what_ifs() -> None:
    """The observer node's replica (one episode) predicts with a handful of ops: the same
    P(right) and the same memory after each commit as the batched what-if path, bit for bit."""
    from dfc_ros.agents.observer import N_LEVELS, RobotReplica, what_if_receiver
    from dfc_ros.envs.remote_pomdp import FeatureLink

    torch.manual_seed(2)
    link = FeatureLink(VQVAE().eval())
    for spec in (RobotSpec("robust"), RobotSpec("paper"), RobotSpec("robust", action_input=True),
                 RobotSpec("paper", action_input=True)):
        robot = Robot(spec).eval()
        fast, general = RobotReplica(robot, link, 1, fused=True), RobotReplica(robot, link, 1, fused=True)
        with torch.no_grad():
            for t in range(40):
                z = torch.randn(1, 8, 8) * 0.3
                p_fast = fast.predict(z)
                rt = general.runtime
                what_if = what_if_receiver(rt.receiver, link, z, torch.arange(N_LEVELS))
                state = (rt.state[0].repeat(1, N_LEVELS, 1), rt.state[1].repeat(1, N_LEVELS, 1))
                logits, _, new_state = rt.step(what_if.features(spec.with_level, spec.action_input), state)
                general._pending = (what_if, new_state)
                assert torch.equal(p_fast, torch.softmax(logits, -1)[:, 1].view(N_LEVELS, 1)), (spec, t)
                bits = torch.tensor([t % N_LEVELS])
                fast.commit(bits)
                general.commit(bits)
                action = torch.tensor([(t // 3) % 2])
                fast.acted(action)
                general.acted(action)
                if t == 20:
                    fast.reset()
                    general.reset()
