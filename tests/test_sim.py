"""The batched physics port equals Gymnasium's CartPole; the camera frames the whole track."""

import gymnasium as gym
import numpy as np
import pytest

from dfc_ros.envs.remote_pomdp import CameraCartPole, RemotePOMDPEnv
from dfc_ros.sim import cartpole
from dfc_ros.sim.episodes import collect_random, collect_training, collect_upright
from dfc_ros.sim.render import DEFAULT_CAMERA


def test_step_batch_matches_gymnasium():
    env = gym.make("CartPole-v1").unwrapped
    rng = np.random.default_rng(0)
    for episode in range(5):
        env.reset(seed=episode)
        state = np.array(env.state, dtype=np.float64)[None]
        for _ in range(200):
            a = int(rng.integers(2))
            obs, _, term, _, _ = env.step(a)
            state = cartpole.step_batch(state, np.array([a]))
            np.testing.assert_allclose(state[0], np.array(env.state, dtype=np.float64), rtol=0, atol=1e-12)
            assert bool(cartpole.terminated(state)[0]) == term
            if term:
                break


def test_control_reward_is_nonnegative_inside_limits():
    rng = np.random.default_rng(1)
    s = rng.uniform([-2.4, -3, -cartpole.THETA_THRESHOLD, -3], [2.4, 3, cartpole.THETA_THRESHOLD, 3], (1000, 4))
    r = cartpole.control_reward(s)
    assert (r >= 0).all() and (r <= cartpole.SURVIVAL_OFFSET).all()


def test_cart_visible_over_the_whole_track():
    for x in (-2.4, 0.0, 2.4):
        frame = DEFAULT_CAMERA.render(np.array([x, 0, 0, 0]))
        assert frame.shape == (160, 360)
        cols = np.nonzero((frame == 255).any(0))[0]  # the cart is drawn at 255
        assert len(cols) > 10, f"cart not visible at x={x}"
        centre = (cols.min() + cols.max()) / 2
        assert abs(centre - (x * DEFAULT_CAMERA.scale + 180)) < 2


def test_subpixel_motion_changes_pixels():
    a = DEFAULT_CAMERA.render(np.array([0.0, 0, 0.0, 0]))
    b = DEFAULT_CAMERA.render(np.array([0.005, 0, 0.0, 0]))  # 0.35 px
    assert (a != b).any()


def test_camera_env_autoreset_and_first_frame_doubled():
    env = CameraCartPole(4, seed=0)
    obs = env.observation()
    assert obs.shape == (4, 2, 160, 360) and obs.dtype == np.uint8
    assert (obs[:, 0] == obs[:, 1]).all()
    for _ in range(300):
        before = env.frame.copy()
        reward, term, trunc = env.step(np.zeros(4, dtype=np.int64))  # always left: falls fast
        # the frame buffers are swapped and redrawn: the observation is still (last, new) frame
        assert (env.frame == DEFAULT_CAMERA.render_batch(env.state)).all()
        assert (env.prev_frame[~term] == before[~term]).all()
        if term.any():
            break
    assert term.any()
    assert (reward[term] == 0).all()
    done_obs = env.observation()[term]
    assert (done_obs[:, 0] == done_obs[:, 1]).all(), "a new episode starts with a doubled frame"
    assert (env.t[term] == 0).all()


def test_gymnasium_api_env():
    env = RemotePOMDPEnv()
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    obs, reward, term, trunc, info = env.step(1)
    assert env.observation_space.contains(obs) and isinstance(reward, float)


def test_upright_episodes_stay_near_upright_and_mix_into_the_training_set():
    """The noisy balancing controller's episodes are long and near upright (what a robot sees);
    ``collect_training`` takes the asked share of them, the rest random-policy, episodes
    numbered apart and the same for the same seed."""
    up, rnd = collect_upright(3000, seed=3), collect_random(3000, seed=3)
    assert len(up) == 3000 and up.step.max() > 100 > rnd.step.max()
    assert np.abs(up.state[:, 2]).mean() < 0.5 * np.abs(rnd.state[:, 2]).mean()  # theta
    mixed = collect_training(4000, seed=3, upright_share=0.25)
    assert len(mixed) == 4000
    assert np.array_equal(mixed.state[:3000], collect_random(3000, 3).state)
    assert np.array_equal(mixed.state[3000:], collect_upright(1000, 3 + 500).state)
    assert mixed.episode[3000] == mixed.episode[2999] + 1
    assert np.array_equal(collect_training(4000, 3, 0.25).state, mixed.state)
    assert np.array_equal(collect_training(500, 3).state, collect_random(500, 3).state)
    with pytest.raises(ValueError, match="upright_share"):
        collect_training(100, 3, 1.5)
