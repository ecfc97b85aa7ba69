"""The remote POMDP: CartPole seen through the observer's camera, many episodes at once.

``CameraCartPole`` steps ``n`` CartPole-v1 episodes (``sim/cartpole.py``, checked equal to
Gymnasium) and renders each new state with the one camera (``sim/render.py``).

- Observation: ``uint8 (n, 2, 160, 360)`` = previous and current frame (first frame doubled
  at reset).
- Action: ``(n,)`` in {0: push left, 1: push right}.
- Reward: ``cartpole.control_reward`` of the new state = 1 - |x|/4.8 - |theta|/(2 pi/15)
  (the paper's reward plus a survival offset of 1, so surviving always pays), and 0 on the
  step that ends the episode by failure.
- Episode end: terminated at |x| > 2.4 or |theta| > 12 deg, truncated after 500 steps.
  Finished episodes reset automatically; ``step`` reports the finished episodes' flags and
  the observation is then the new episode's first one.

``RemotePOMDPEnv`` wraps one episode in the Gymnasium ``Env`` API (the robot's view when the
channel is ideal), for users who want a standard environment.

``FeatureLink`` is the observer's codec on a batch: encode once (from the frames, with
``codec/fast_encoder.py``), quantize with a per-episode codebook choice, and the
robot-side lookup. Training and evaluation use it; the nodes use the same VQVAE calls one
step at a time.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from dfc_ros.codec.fast_encoder import BackgroundEncoder
from dfc_ros.codec.vqvae import MAX_BITS, VQVAE
from dfc_ros.sim import cartpole
from dfc_ros.sim.episodes import collect_random
from dfc_ros.sim.render import DEFAULT_CAMERA, Camera


class CameraCartPole:
    def __init__(self, n: int, seed: int, camera: Camera = DEFAULT_CAMERA, max_steps: int = cartpole.MAX_STEPS):
        self.n = n
        self.camera = camera
        self.max_steps = max_steps
        self.rng = np.random.default_rng(seed)
        self.state = cartpole.reset_states(self.rng, n)
        self.t = np.zeros(n, dtype=np.int64)
        self.frame = camera.render_batch(self.state)
        self.prev_frame = self.frame.copy()

    def observation(self) -> np.ndarray:
        return np.stack([self.prev_frame, self.frame], 1)

    def obs_tensor(self) -> torch.Tensor:
        """Float observation in [0, 1] for the encoder."""
        return torch.from_numpy(self.observation()).float().mul_(1.0 / 255.0)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Apply ``action``; returns (reward, terminated, truncated) of the step just taken."""
        self.state = cartpole.step_batch(self.state, np.asarray(action))
        self.t += 1
        terminated = cartpole.terminated(self.state)
        truncated = ~terminated & (self.t >= self.max_steps)
        reward = np.where(terminated, 0.0, cartpole.control_reward(self.state))
        done = terminated | truncated
        if done.any():
            self.state[done] = cartpole.reset_states(self.rng, int(done.sum()))
            self.t[done] = 0
        # Two frame buffers, swapped: the new frame is drawn over the one two steps old (the
        # frames are this object's own; copy them to keep them past the next step).
        frame = self.camera.render_batch(self.state, out=self.prev_frame)
        self.prev_frame, self.frame = self.frame, frame
        if done.any():  # a new episode's first frame is doubled
            self.prev_frame[done] = frame[done]
        return reward, terminated, truncated


class FeatureLink:
    """Encoder + quantizer ensemble applied to a batch, with per-episode codebook choice."""

    def __init__(self, vqvae: VQVAE, camera: Camera = DEFAULT_CAMERA, background_encoder: bool = True):
        """``background_encoder``: ``encode_frames`` with ``codec/fast_encoder.py`` (where
        it fits the encoder and camera); False: the dense encoder (the benchmark's baseline)."""
        self.vqvae = vqvae.eval()
        self.vqvae_camera = camera
        background = camera.background()
        # The VQ-VAE is frozen wherever a link is used (robot / observer training, evaluation).
        self._frames_encoder = (BackgroundEncoder(vqvae.encoder, background)
                                if background_encoder and BackgroundEncoder.fits(vqvae.encoder, background) else None)

    @torch.no_grad()
    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        return self.vqvae.encode(obs)

    def encode_frames(self, prev: np.ndarray, cur: np.ndarray) -> torch.Tensor:
        """``encode`` of the observation stacked from the uint8 frames ``(N, H, W)`` of this
        link's camera, without making it: ``codec/fast_encoder.py`` (the same features up
        to float rounding, 2.5-3x faster)."""
        if self._frames_encoder is None:
            return self.encode(torch.from_numpy(np.stack([prev, cur], 1)).float().mul_(1.0 / 255.0))
        return self._frames_encoder.encode(prev, cur)

    @torch.no_grad()
    def feature_stats(self, n: int = 1024, seed: int = 0, min_std: float = 0.05) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-dimension mean and std ``(64,)`` of the 6-bit quantized features over
        random-state frame pairs: the fixed input standardisation of every network fed
        features (the latents are ~0.2 in scale, too small for the LSTM gates). ``min_std``
        keeps near-constant dimensions from being blown up."""
        data = collect_random(n, seed)
        cam = self.vqvae_camera
        prev, cur = cam.render_batch(data.prev_state), cam.render_batch(data.state)
        zq = torch.cat([self.vqvae.quantize(self.encode_frames(prev[i : i + 256], cur[i : i + 256]), MAX_BITS)[1]
                        for i in range(0, n, 256)]).reshape(n, -1)
        return zq.mean(0), zq.std(0).clamp_min(min_std)

    @torch.no_grad()
    def quantize(self, z: torch.Tensor, bits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-episode codebook: returns (indices ``(N, 8)``, robot-side features ``(N, 64)``).

        Where ``bits == 0`` nothing is sent: indices are -1 and the features zeros.
        """
        idx_all, zq_all = self.vqvae.quantize_all(z)  # (N, 6, F), (N, 6, F, D)
        level = (bits.clamp(1, MAX_BITS) - 1).long()
        rows = torch.arange(len(z))
        idx = torch.where((bits > 0).unsqueeze(1), idx_all[rows, level], torch.full_like(idx_all[:, 0], -1))
        zq = zq_all[rows, level].reshape(len(z), -1) * (bits > 0).unsqueeze(1).float()
        return idx, zq


class RemotePOMDPEnv(gym.Env):
    """One CartPole episode seen through the camera (Gymnasium API).

    Observation space: ``Box(0, 255, (2, 160, 360), uint8)``; action space ``Discrete(2)``;
    reward, termination and truncation as in ``CameraCartPole``.
    """

    metadata = {"render_modes": []}

    def __init__(self, camera: Camera = DEFAULT_CAMERA, max_steps: int = cartpole.MAX_STEPS):
        self.camera = camera
        self.max_steps = max_steps
        self.observation_space = gym.spaces.Box(0, 255, (2, camera.height, camera.width), np.uint8)
        self.action_space = gym.spaces.Discrete(2)
        self._env: CameraCartPole | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._env = CameraCartPole(1, int(self.np_random.integers(2**31)), self.camera, self.max_steps)
        return self._env.observation()[0], {"state": self._env.state[0].copy()}

    def step(self, action):
        assert self._env is not None, "call reset() first"
        # Keep the final state/frame (no autoreset): the episode ends here for Gymnasium users.
        state = cartpole.step_batch(self._env.state, np.array([int(action)]))
        self._env.t += 1
        terminated = bool(cartpole.terminated(state)[0])
        truncated = not terminated and bool(self._env.t[0] >= self.max_steps)
        reward = 0.0 if terminated else float(cartpole.control_reward(state)[0])
        self._env.state = state
        self._env.prev_frame = self._env.frame
        self._env.frame = self.camera.render_batch(state)
        return self._env.observation()[0], reward, terminated, truncated, {"state": state[0].copy()}
