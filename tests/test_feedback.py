"""Observers on a lossy channel: their copies of the robot side follow the robot's feedback
(what it reports it received), in the batched system and in the node's per-step code alike."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dfc_ros import checkpoint, models_registry
from dfc_ros.agents.observer import (
    HeldCopy,
    Observer,
    ObserverMemory,
    ObserverRuntime,
    ObserverSpec,
    RobotReplica,
    SideInputs,
    VoIObserver,
    input_dim,
)
from dfc_ros.agents.robot import Robot, RobotSpec
from dfc_ros.codec.vqvae import VQVAE, load_vqvae
from dfc_ros.envs.erasure import Erasures, uniform
from dfc_ros.envs.system import RemoteSystem
from dfc_ros.nodes.cores import ChannelCore, ObserverCore, RobotCore, load_observer_models
from dfc_ros.sim import cartpole

REPLICA_C = models_registry.model_path("observer_C_beta0.1_robust_replica")


@pytest.fixture(scope="module")
def shipped() -> tuple[VQVAE, Robot]:
    return load_vqvae(models_registry.vqvae_path()).eval(), Robot.load(models_registry.robot_path("robust"))


def test_erasure_pattern_is_keyed_by_message() -> None:
    e = Erasures(0.3, seed=4)
    episodes, steps = np.arange(200).repeat(50), np.tile(np.arange(50), 200)
    erased = e.erased(episodes, steps)
    assert 0.27 < erased.mean() < 0.33  # binomial(10000, 0.3): sd 0.005
    # The same message, asked alone or in another order, gets the same draw.
    assert all(bool(e.erased(int(a), int(b))[0]) == x for a, b, x in zip(episodes[::97], steps[::97], erased[::97]))
    assert not Erasures(0.3, seed=5).erased(episodes, steps).tolist() == erased.tolist()
    assert not Erasures(0.0, seed=4).erased(episodes, steps).any()
    ranged = Erasures((0.0, 0.2), seed=4).probability(np.arange(1000))
    assert ranged.min() >= 0.0 and ranged.max() <= 0.2 and 0.08 < ranged.mean() < 0.12
    assert 0.0 <= float(uniform(1, 2, 3)[0]) < 1.0
    for bad in (-0.1, 1.5, (0.3, 0.1)):
        with pytest.raises(ValueError, match="loss probability"):
            Erasures(bad, seed=0)


def test_copies_follow_what_the_robot_received(shipped: tuple[VQVAE, Robot]) -> None:
    """A replica and a held copy told what the robot received stay equal to the robot; told
    nothing (open loop) they drift from it at the first loss."""
    vq, robot = shipped
    n = 8
    system = RemoteSystem(n, seed=7, vqvae=vq, robot=robot, loss=0.4)
    synced, open_loop = RobotReplica(robot, system.link, n), RobotReplica(robot, system.link, n)
    held = HeldCopy(vq, n)
    drift = 0.0
    for _ in range(40):
        z = system.observe()
        bits = torch.full((n,), 2, dtype=torch.long)
        for copy in (synced, open_loop, held):
            copy.predict(z)
            copy.commit(bits)
        res = system.transmit(bits.numpy())
        synced.received(torch.as_tensor(res.delivered_bits))
        held.received(torch.as_tensor(res.delivered_bits))
        live = ~res.done  # a finished slot's robot was reset; the copies are reset with it below
        rt = system.robot.receiver
        torch.testing.assert_close(synced.runtime.receiver.held[live], rt.held[live], rtol=0, atol=0)
        torch.testing.assert_close(held.held[live], rt.held[live], rtol=0, atol=0)
        drift = max(drift, float((open_loop.runtime.receiver.held[live] - rt.held[live]).abs().max()))
        if res.done.any():
            mask = torch.as_tensor(res.done)
            for copy in (synced, open_loop, held):
                copy.reset(mask)
    assert drift > 0  # open loop, the copy believes erased messages arrived


def test_voi_baseline_resends_what_was_lost(shipped: tuple[VQVAE, Robot]) -> None:
    vq, robot = shipped
    n = 16
    system = RemoteSystem(n, seed=11, vqvae=vq, robot=robot, loss=1.0)  # every message lost
    voi = VoIObserver(robot, system.link, n, threshold=0.1)
    sent_after_loss = 0
    for t in range(30):
        bits = voi.choose(system.observe())
        res = system.transmit(bits)
        voi.robot_acted(res.action, res.delivered_bits)
        if t:
            sent_after_loss += int((bits > 0).sum())
    # The robot has never received anything: a synced replica knows it and keeps sending.
    assert sent_after_loss >= 29 * n * 0.9


def _loss_estimate_observer(path) -> object:
    """The shipped replica observer with the loss estimate input, its weights on it random and
    large (so the estimate changes choices)."""
    from dfc_ros.train.observer import init_weights

    start = Observer.load(REPLICA_C)
    spec = ObserverSpec(**{**start.spec.__dict__, "loss_estimate": True})
    grown = Observer(spec)
    weights = init_weights(start, grown, "shipped")
    torch.manual_seed(0)
    weights["trunk.lstm.weight_ih_l0"][:, -1] = 3.0 * torch.randn(len(weights["trunk.lstm.weight_ih_l0"]))
    grown.net.load_state_dict(weights)
    checkpoint.save(grown, path, spec)
    return path


@pytest.mark.skipif(not checkpoint.exists(REPLICA_C), reason="shipped replica observer missing")
@pytest.mark.parametrize("which", ["shipped", "loss_estimate", "action_input_toggled"])
def test_node_core_and_batched_system_choose_alike_on_one_erasure_pattern(shipped: tuple[VQVAE, Robot], which: str,
                                                                          tmp_path) -> None:
    """The shipped Level C replica observer (and one with the loss estimate input, and the shipped
    robot with and without its previous action as input) over a 30 % erasure channel: the batched system (training /
    ``dfc eval``: one slot, its own encoder and batched what-ifs) and the nodes' per-step code
    (``ObserverCore`` with the fast encoder, the relay's ``ChannelCore``, ``RobotCore``) make the
    same choices and the robot the same actions, every step."""
    vq, robot = shipped
    seed, loss = 21, 0.3
    path = REPLICA_C if which != "loss_estimate" else _loss_estimate_observer(tmp_path / "observer_le")
    robot_path = None
    if which == "action_input_toggled":  # the shipped robot's weights with its action input (the
        from dfc_ros.agents.robot import ACTION_CODES  # last inputs) dropped, or added at random

        has = robot.spec.action_input
        other = Robot(RobotSpec("robust", action_input=not has))
        weights = dict(robot.net.state_dict())
        torch.manual_seed(3)
        w, mean, std = (weights[k] for k in ("trunk.lstm.weight_ih_l0", "trunk.in_mean", "trunk.in_std"))
        if has:
            w, mean, std = w[:, :-ACTION_CODES], mean[:-ACTION_CODES], std[:-ACTION_CODES]
        else:
            w = torch.cat([w, 0.5 * torch.randn(len(w), ACTION_CODES)], 1)
            mean, std = torch.cat([mean, torch.zeros(ACTION_CODES)]), torch.cat([std, torch.ones(ACTION_CODES)])
        weights.update({"trunk.lstm.weight_ih_l0": w, "trunk.in_mean": mean, "trunk.in_std": std})
        other.net.load_state_dict(weights)
        robot = other.eval()
        robot_path = tmp_path / "robot_action_input_toggled"
        checkpoint.save(robot, robot_path, robot.spec)
        robot = Robot.load(robot_path)
    system = RemoteSystem(1, seed=seed, vqvae=vq, robot=robot, loss=loss)
    batched = ObserverRuntime.greedy_with(Observer.load(path), robot, system.link, 1)
    state0 = system.env.state[0].copy()
    choices, actions, loss_estimates = [], [], []
    for _ in range(cartpole.MAX_STEPS):
        bits = batched.choose(system.observe())
        res = system.transmit(bits)
        batched.robot_acted(res.action, res.delivered_bits)
        choices.append(int(bits[0]))
        actions.append(int(res.action[0]))
        loss_estimates.append(batched.memory.loss.clone())
        if res.done[0]:
            break
    assert sum(choices) > 0 and (system.erasures.erased(0, np.arange(len(choices))) & (np.array(choices) > 0)).any()

    _, policy, _ = load_observer_models("C", 0.1, "robust", None, path, -1, robot_path=robot_path)
    obs_core = ObserverCore(vq, policy)
    channel = ChannelCore(loss, 0.0, 0.0, seed=seed, lockstep=True)
    rob_core = RobotCore(vq, robot)
    state, node_choices, node_actions = state0[None].copy(), [], []
    applied = -1
    for t in range(len(choices)):
        bits, payload = obs_core.step(0, t, float(state[0, 0]), float(state[0, 2]), applied)
        if channel.erase(0, t, bits):
            bits, payload = 0, b""  # lockstep: the relay forwards a "nothing received" marker
        r = rob_core.receive(0, t, bits, payload)
        obs_core.robot_acted(0, t, r.action, bits=r.codebook_bits)
        node_choices.append(obs_core._last_bits)
        node_actions.append(r.action)
        state = cartpole.step_batch(state, np.array([r.action]))
        applied = r.action
    assert node_choices == choices
    assert node_actions == actions
    # the node learns of a loss at its next step: the last step's is never reported
    lost = system.erasures.erased(0, np.arange(len(choices) - 1)) & (np.array(choices[:-1]) > 0)
    assert obs_core.lost_messages == int(lost.sum()) > 0
    assert isinstance(policy, ObserverRuntime)
    torch.testing.assert_close(policy.memory.loss, loss_estimates[-2])
    assert (float(policy.memory.loss[0]) > 0) == (which == "loss_estimate")


@pytest.mark.parametrize("action_input", [False, True], ids=["shipped", "action-input"])
def test_robot_runtime_is_what_the_replica_copies(shipped: tuple[VQVAE, Robot], action_input: bool) -> None:
    """The replica's P(right) for the level the robot received is the robot's own; a robot that
    reads its previous action (random weights here) too, its replica told the robot's actions."""
    vq, robot = shipped
    if action_input:
        torch.manual_seed(5)
        robot = Robot(RobotSpec("robust", action_input=True)).eval()
    n = 4
    system = RemoteSystem(n, seed=3, vqvae=vq, robot=robot, loss=0.5)
    replica = RobotReplica(robot, system.link, n)
    for _ in range(20):
        z = system.observe()
        p = replica.predict(z)
        bits = torch.full((n,), 3, dtype=torch.long)
        replica.commit(bits)
        res = system.transmit(bits.numpy())
        replica.received(torch.as_tensor(res.delivered_bits))
        replica.acted(res.action)
        got = torch.as_tensor(res.delivered_bits)
        live = torch.as_tensor(~res.done)
        np.testing.assert_allclose(p[got, torch.arange(n)][live].numpy(), res.prob_right[live.numpy()], atol=1e-5)
        if res.done.any():
            replica.reset(torch.as_tensor(res.done))


def test_channel_sweep_covers_every_observer_of_each_level(tmp_path) -> None:
    """Random-weight models named as shipped ones: every observer kind of each level is a scheme,
    each evaluated at every loss with its level's own figure; the files and tables are written."""
    from dfc_ros.agents.estimator import Estimator, EstimatorSpec
    from dfc_ros.eval import channel_sweep

    torch.manual_seed(0)
    checkpoint.save(VQVAE(), tmp_path / "vqvae", {})
    checkpoint.save(Robot(RobotSpec("robust")), tmp_path / "robot_robust", RobotSpec("robust"))
    checkpoint.save(Estimator(EstimatorSpec()), tmp_path / "estimator", EstimatorSpec())
    for name, spec in {"observer_C_beta0.1_robust": ObserverSpec("C", 0.1),
                       "observer_C_beta0.1_robust_replica": ObserverSpec("C", 0.1, replica=True),
                       "observer_B_beta0.001_robust_distortion": ObserverSpec("B", 0.001, distortion=True)}.items():
        checkpoint.save(Observer(spec), tmp_path / name, spec)
    result = channel_sweep.sweep((0.5,), {"C": 2, "B": 2}, seed=1, models_dir=tmp_path, levels=("C", "B"),
                                 echo=lambda s: None)
    by_level = {lv: {r["scheme"] for r in result["rows"] if r["level"] == lv} for lv in ("C", "B")}
    assert by_level["C"] == {"static-1", "static-2", "static-6", "voi threshold=0.1", "dynamic-C beta=0.1",
                             "dynamic-C beta=0.1 replica"}
    assert by_level["B"] == {"static-1", "static-2", "static-6", "dynamic-B beta=0.001 distortion"}
    assert len(result["rows"]) == 6 + 4
    assert channel_sweep.command(result).endswith(f" --models {tmp_path}")  # not the shipped models
    assert all(r["state_mse"] is not None for r in result["rows"] if r["level"] == "B")
    lossy = [r for r in result["rows"] if r["loss"] == 0.5 and r["scheme"] == "static-6"]
    assert all(r["delivered_fraction"] < 1.0 for r in lossy)
    js, png = channel_sweep.write(result, tmp_path / "out")
    assert png.stat().st_size > 0 and json.loads(js.read_text())["episodes"] == {"C": 2, "B": 2}
    table = (tmp_path / "out" / "channel_sweep.md").read_text()
    assert "Level C (mean episode length" in table and "Level B (state MSE" in table


def test_loss_estimate_tracks_the_erasures_the_robot_reports(tmp_path) -> None:
    """``ObserverMemory``'s loss estimate: moved only by messages sent, towards the fraction the
    robot reported lost (two delivered ones assumed at the start), reset per episode; an observer
    trained with it reads it as its last input and keeps the flag through its checkpoint."""
    n, steps = 3, 2000
    memory = ObserverMemory(n, loss_estimate=True)
    rng = np.random.default_rng(0)
    p_loss = torch.tensor([0.0, 0.1, 0.3])
    memory.sent(torch.tensor([1, 1, 0]))  # slot 2 sends nothing: its estimate stays
    memory.received(torch.tensor([1, 0, 0]))
    assert torch.allclose(memory.loss, torch.tensor([0.0, 1 / 3, 0.0]))
    for _ in range(steps):
        sent = torch.as_tensor(rng.integers(0, 3, n))
        erased = torch.as_tensor(rng.random(n)) < p_loss
        memory.sent(sent)
        memory.received(torch.where(erased, torch.zeros_like(sent), sent))
    assert torch.all((memory.loss - p_loss).abs() < 0.15) and memory.loss[0] == 0.0
    z = torch.zeros(n, 8, 8)
    assert torch.equal(memory.features(z)[:, -1], memory.loss)
    memory.reset(torch.tensor([False, True, False]))
    assert memory.loss[1] == 0.0 and memory.messages[1] == 0 and memory.loss[2] > 0
    plain = ObserverMemory(n)
    assert plain.features(z).shape[1] == input_dim(False) == memory.features(z).shape[1] - 1
    spec = ObserverSpec("C", 0.1, replica=True, loss_estimate=True)
    observer = Observer(spec)
    assert observer.net.trunk.in_dim == input_dim(True, loss_estimate=True) == input_dim(True) + 1
    checkpoint.save(observer, tmp_path / "obs", spec)
    loaded = Observer.load(tmp_path / "obs")
    assert loaded.spec.loss_estimate and ObserverRuntime(loaded, 1, side=SideInputs()).memory.loss_estimate


def test_fine_tuning_a_plain_observer_adds_the_loss_input_with_zero_weights() -> None:
    """``init`` from an observer without the loss estimate: the new input starts at zero weight,
    so the fine-tuning begins from exactly the old policy, whatever the estimate reads."""
    from dfc_ros.train.observer import init_weights

    torch.manual_seed(0)
    start = Observer(ObserverSpec("C", 0.1, replica=True))
    grown = Observer(ObserverSpec("C", 0.1, replica=True, loss_estimate=True))
    grown.net.load_state_dict(init_weights(start, grown, "start"))
    x = torch.randn(5, grown.net.trunk.in_dim)
    state = start.net.initial_state(5)
    with torch.no_grad():
        logits, value, _ = start.net.step(x[:, :-1], state)
        logits_grown, value_grown, _ = grown.net.step(x, state)
    torch.testing.assert_close(logits_grown, logits)
    torch.testing.assert_close(value_grown, value)
    with pytest.raises(ValueError, match="differ"):
        init_weights(grown, start, "grown")  # the other way round drops an input: refused


def test_channel_sweep_merge_keeps_the_other_levels() -> None:
    """``dfc channel-sweep --update``: the levels swept now replace theirs, the others stay;
    a sweep of other losses, seed or robot is refused."""
    from dfc_ros.eval.channel_sweep import command, merge

    def run(levels: list[str], tag: str, episodes: dict[str, int]) -> dict:
        return {"losses": [0.0, 0.3], "seed": 7, "robot": "robust", "levels": levels, "episodes": episodes,
                "seconds": 1.0, "rows": [{"level": lv, "scheme": tag} for lv in levels]}

    merged = merge(run(["C", "B"], "old", {"C": 100, "B": 30}), run(["A", "B"], "new", {"A": 20, "B": 10}))
    assert merged["levels"] == ["C", "B", "A"] and merged["episodes"] == {"C": 100, "B": 10, "A": 20}
    assert sorted((r["level"], r["scheme"]) for r in merged["rows"]) == [("A", "new"), ("B", "new"), ("C", "old")]
    assert merged["seconds"] == 2.0
    assert command(merged) == ("dfc channel-sweep --levels C,B,A --losses 0,0.3 --seed 7 --episodes 100 "
                               "--episodes-b 10 --episodes-a 20")  # the report's "Regenerate" line
    with pytest.raises(ValueError, match="seed"):
        merge(run(["C"], "old", {"C": 1}), {**run(["A"], "new", {"A": 1}), "seed": 8})
