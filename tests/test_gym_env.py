"""The observer's problem as a Gymnasium environment (``dfc_ros/RemoteCartPole-v0``,
``envs/gym_env.py``): the registration, Gymnasium's environment checker, the observation layout
against the encoder, the rewards of the three levels, the final observation of a truncated
episode against the episode going on, the vector environment's autoreset, and a few thousand
steps of stable-baselines3 PPO on it. Real shipped models throughout."""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import dfc_ros.envs
from dfc_ros.envs import gym_env
from dfc_ros.envs.remote_pomdp import FeatureLink
from dfc_ros.envs.system import DEFAULT_SURVIVAL

torch.set_num_threads(1)

ID = dfc_ros.envs.ENV_ID
# The checker's notes on the unbounded parts (the encoder's features, the latent distortion):
# true of the observation, not a fault.
UNBOUNDED = ("minimum value is -infinity", "maximum value is infinity")


@pytest.mark.parametrize("options", [{"level": "C", "beta": 0.1},
                                     {"level": "B", "replica": True, "distortion": True, "estimate": True}])
def test_passes_gymnasium_env_checker(options: dict) -> None:
    env = gym.make(ID, **options)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    other = [str(w.message) for w in caught if not any(u in str(w.message) for u in UNBOUNDED)]
    assert not other, other
    side = 7 * options.get("replica", 0) + 7 * options.get("distortion", 0) + 14 * options.get("estimate", 0)
    assert env.observation_space.shape == (75 + side,)
    assert env.action_space == gym.spaces.Discrete(7)


def test_registered_on_import_and_by_module_prefix() -> None:
    """In a fresh interpreter: ``import dfc_ros`` alone registers nothing (it stays free of
    gymnasium), ``gymnasium.make("dfc_ros.envs:...")`` imports and registers, and ``make_vec``
    takes the vector entry point."""
    code = (
        "import gymnasium as gym, dfc_ros\n"
        f"assert {ID!r} not in gym.registry\n"
        f"env = gym.make('dfc_ros.envs:{ID}', beta=0.2)\n"
        "print(type(env.unwrapped).__name__, env.unwrapped.config.beta)\n"
        f"v = gym.make_vec({ID!r}, num_envs=3)\n"
        "print(type(v).__name__, v.num_envs, v.observation_space.shape, v.metadata['autoreset_mode'])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[:2] == ["RemoteCartPoleEnv 0.2",
                                         "RemoteCartPoleVectorEnv 3 (3, 75) AutoresetMode.SAME_STEP"]


def test_observation_layout() -> None:
    """The first 64 values are the encoder's output for the frame pair (checked with the dense
    encoder, not the environment's fast one); then one-hots of the robot's last action and the
    level sent, and the age of information / 10."""
    env = gym_env.RemoteCartPoleEnv(level="C", beta=0.1)
    obs, info = env.reset(seed=7)
    system = env._problem.system
    dense = FeatureLink(env.models.vqvae, system.env.camera, background_encoder=False)
    frame = system.env.camera.render_batch(info["state"][None])
    z = dense.encode_frames(frame, frame).reshape(-1).numpy()
    np.testing.assert_allclose(obs[:64], z, atol=1e-4)
    assert obs[64:75].tolist() == [1, 0, 0] + [1, 0, 0, 0, 0, 0, 0] + [0]  # no action yet, nothing sent, AoI 0
    for t, bits in enumerate([3, 0, 0, 5, 0]):
        obs, _, terminated, truncated, info = env.step(bits)
        assert not (terminated or truncated)
        assert obs[64:67].tolist() == np.eye(3)[info["robot_action"] + 1].tolist()
        assert obs[67:74].tolist() == np.eye(7)[bits].tolist()
        aoi = [0, 1, 2, 0, 1][t]
        assert obs[74] == pytest.approx(aoi / 10)


@pytest.mark.parametrize("level", ["A", "B", "C"])
def test_reward_is_the_levels_minus_beta_bits(level: str) -> None:
    beta = 0.05
    env = gym_env.RemoteCartPoleEnv(level=level, beta=beta)
    env.reset(seed=1)
    for bits in [6, 0, 2, 0, 1, 4]:
        _, reward, terminated, truncated, info = env.step(bits)
        quality = {"A": info.get("psnr_db"), "B": None if "state_mse" not in info else -info["state_mse"],
                   "C": info["control_reward"]}[level]
        assert quality is not None
        assert reward == pytest.approx(quality + DEFAULT_SURVIVAL[level] - beta * bits)
    assert DEFAULT_SURVIVAL["B"] == 0.1


def test_truncated_final_observation_is_the_episode_going_on() -> None:
    """At the 500th step the system starts the next episode; the final observation it returns
    is what the observer would have seen had the episode gone on (a twin without the limit)."""
    cfg = gym_env.RemoteCartPoleConfig(level="C", beta=0.1, replica=True)
    models = gym_env.Models.load(cfg)
    ended, twin = (gym_env.ObserverProblem(cfg, models, 1, seed=11) for _ in range(2))
    twin.system.env.max_steps = 10**6
    for t in range(500):
        res, _, final = ended.step(np.array([6]))
        twin_res, _, twin_final = twin.step(np.array([6]))
        assert twin_final is None
        if t < 499:
            assert final is None, f"the episode ended at step {t + 1}: pick a seed the 6-bit robot balances"
    assert res.truncated[0] and not twin_res.done[0]
    assert final is not None
    np.testing.assert_allclose(final[0], twin.obs[0], atol=1e-5)
    assert ended.obs[0, 64:75].tolist() == [1, 0, 0] + [1, 0, 0, 0, 0, 0, 0] + [0]  # the next episode's start


def test_vector_env_is_the_batched_system_with_same_step_autoreset() -> None:
    n = 4
    envs = gym.make_vec(ID, num_envs=n, level="C", beta=0.1)
    assert isinstance(envs, gym_env.RemoteCartPoleVectorEnv)
    obs, _ = envs.reset(seed=5)
    again, _ = envs.reset(seed=5)
    np.testing.assert_array_equal(obs, again)
    assert obs.shape == (n, 75) and obs in envs.observation_space
    finished = 0
    for _ in range(200):  # sending nothing, the pole falls in a few dozen steps
        obs, reward, terminated, truncated, info = envs.step(np.zeros(n, np.int64))
        assert obs in envs.observation_space and reward.shape == (n,)
        done = terminated | truncated
        if done.any():
            assert info["_final_obs"].tolist() == done.tolist()
            for row in np.flatnonzero(done):
                assert info["final_obs"][row] in envs.single_observation_space
                assert obs[row, 64:75].tolist() == [1, 0, 0] + [1, 0, 0, 0, 0, 0, 0] + [0]  # new episode
                assert not np.array_equal(info["final_obs"][row], obs[row])
            assert info["final_info"]["_bits"].tolist() == done.tolist()
            finished += int(done.sum())
    assert finished >= n
    with pytest.raises(ValueError, match="actions must be in 0..6"):
        envs.step(np.full(n, 7))
    with pytest.raises(ValueError, match="partial resets"):
        envs.reset(options={"reset_mask": np.ones(n, bool)})


def test_vector_env_of_one_matches_the_single_env() -> None:
    single = gym_env.RemoteCartPoleEnv(level="C", beta=0.1)
    vector = gym_env.RemoteCartPoleVectorEnv(num_envs=1, level="C", beta=0.1)
    obs, _ = single.reset(seed=3)
    vobs, _ = vector.reset(seed=3)
    np.testing.assert_array_equal(obs, vobs[0])
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(3000):  # until two episodes have ended (mostly silence: the robot falls)
        if ends >= 2:
            break
        bits = int(rng.choice([0] * 9 + [1, 6]))
        obs, reward, terminated, truncated, _ = single.step(bits)
        vobs, vreward, vterm, vtrunc, info = vector.step(np.array([bits]))
        assert reward == vreward[0] and terminated == vterm[0] and truncated == vtrunc[0]
        if terminated or truncated:
            np.testing.assert_array_equal(obs, info["final_obs"][0])
            obs, _ = single.reset()
            ends += 1
        np.testing.assert_array_equal(obs, vobs[0])
    assert ends >= 2


def test_bad_options_and_actions() -> None:
    with pytest.raises(ValueError, match="unknown RemoteCartPole option"):
        gym.make(ID, levle="C")
    with pytest.raises(ValueError, match="level must be one of"):
        gym.make(ID, level="D")
    with pytest.raises(ValueError, match="estimate inputs are Level B's"):
        gym.make(ID, level="C", estimate=True)
    with pytest.raises(ValueError, match="robot must be one of"):
        gym.make(ID, robot="jpeg")
    env = gym_env.RemoteCartPoleEnv()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action must be in 0..6"):
        env.step(7)


def test_stable_baselines3_ppo_trains_on_it() -> None:
    """PPO (MlpPolicy) for 2048 steps at a beta where every bit costs more than a step of
    control earns: it runs, its actions are valid, and its policy's expected bits fall from
    the untrained policy's ~3 (to 1.60-1.74 with seeds 0, 1, 2)."""
    import stable_baselines3 as sb3  # a test dependency (setup.sh installs it): missing, this fails
    env = gym.make(ID, level="C", beta=1.0)
    model = sb3.PPO("MlpPolicy", env, n_steps=512, batch_size=128, seed=0, device="cpu", verbose=0)

    def expected_bits(observations: np.ndarray) -> float:
        with torch.no_grad():
            dist = model.policy.get_distribution(torch.as_tensor(observations))
        probs = dist.distribution.probs.numpy()
        return float((probs * np.arange(7)).sum(1).mean())

    probe_env = gym_env.RemoteCartPoleEnv(level="C", beta=1.0)
    probe = [probe_env.reset(seed=s)[0] for s in range(32)]
    probe += [probe_env.step(2)[0] for _ in range(16)]
    probe_obs = np.stack(probe)
    before = expected_bits(probe_obs)
    model.learn(total_timesteps=2048)
    after = expected_bits(probe_obs)
    obs, _ = env.reset(seed=123)
    for _ in range(50):
        action, _ = model.predict(obs, deterministic=False)
        assert env.action_space.contains(int(action))
        obs, _, terminated, truncated, _ = env.step(int(action))
        if terminated or truncated:
            obs, _ = env.reset()
    assert before == pytest.approx(3.0, abs=0.1)
    assert after < before - 0.5, (before, after)


def test_shipped_observer_acts_on_it_as_in_evaluation() -> None:
    """The shipped Level C replica observer, its LSTM stepped on the environment's observations,
    chooses what it chooses in evaluation's loop (``ObserverRuntime`` on a ``RemoteSystem`` of
    the same seed), step for step: the observation is the observer's input."""
    from dfc_ros import models_registry
    from dfc_ros.agents.observer import Observer, ObserverRuntime
    from dfc_ros.envs.system import RemoteSystem

    n, seed = 4, 21
    observer = Observer.load(models_registry.observer_path("C", 0.1, replica=True))
    cfg = gym_env.RemoteCartPoleConfig(level="C", beta=0.1, replica=True)
    models = gym_env.Models.load(cfg)
    problem = gym_env.ObserverProblem(cfg, models, n, seed)
    system = RemoteSystem(n, seed, models.vqvae, models.robot)
    runtime = ObserverRuntime.greedy_with(observer, models.robot, system.link, n)
    state = observer.net.initial_state(n)
    sent = 0
    for _ in range(150):
        with torch.no_grad():
            logits, _, state = observer.net.step(torch.as_tensor(problem.obs), state)
        bits = logits.argmax(-1).numpy()
        expected = runtime.choose(system.observe())
        res = system.transmit(expected)
        runtime.robot_acted(res.action)
        assert bits.tolist() == expected.tolist()
        env_res, _, _ = problem.step(bits)
        assert env_res.action.tolist() == res.action.tolist()
        sent += int((bits > 0).sum())
        if res.done.any():
            mask = torch.as_tensor(res.done)
            runtime.reset(mask)
            keep = (~mask).float().view(1, -1, 1)
            state = (state[0] * keep, state[1] * keep)
    assert 0 < sent < 150 * n  # it both sends and keeps silent


def test_loss_estimate_observation_follows_the_erasures() -> None:
    """With ``loss_estimate`` the observation's last entry is the observer's estimate of the
    erasure probability from the robot's feedback: 0 on a clean link, near the loss on a lossy one."""
    last = {}
    for loss in (0.0, 0.5):
        env = gym.make(ID, level="C", beta=0.1, loss=loss, loss_estimate=True)
        obs, _ = env.reset(seed=3)
        assert obs.shape == (76,) and obs in env.observation_space and obs[-1] == 0.0
        for _ in range(60):
            obs, _, terminated, truncated, _ = env.step(6)
            assert obs in env.observation_space and not (terminated or truncated)
        last[loss] = float(obs[-1])
    assert last[0.0] == 0.0 and 0.25 < last[0.5] < 0.75
