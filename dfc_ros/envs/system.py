"""The whole remote POMDP in one process, batched: camera -> encoder -> (codebook choice) ->
quantizer -> robot-side memory -> robot action -> physics.

One step, for every episode slot:
  1. ``observe()``: encode the current observation -> ``z`` (the observer's input);
  2. ``transmit(bits[, measured])``: quantize with the chosen codebook (0 = nothing sent), the
     robot side receives, the Level B estimator and the Level A reconstruction are updated
     (when enabled), the robot acts, physics steps.
The per-step measurements (``StepResult``) feed the observer rewards of every level and the
evaluation metrics, so training and evaluation measure the same thing.

Channel: with ``loss > 0`` each sent message is erased with that probability (the bits are
paid all the same; ``envs/erasure.py``: one draw per (episode, step), the relay's pattern;
a range ``(lo, hi)`` draws each episode's probability in it); the robot side treats an
erasure exactly like "no transmission". ``StepResult.delivered_bits`` is what the robot
received, the ``codebook_bits`` its Action reports: the observer's feedback
(``robot_acted(action, received)``). The slots number their episodes as the sim does (slot
i's first is i, then the next free id as each ends), so with one slot the ids are 0, 1, 2, ...
A message late for the robot's deadline is an erasure too (the real-time robot node acts on
silence and drops it), so the step-level model has no separate delay; the ROS-level relay
(``nodes/channel_node.py``) adds real delay and jitter.

``ImageRemoteSystem`` is the same loop over an image-codec link (the dynamic-JPEG observer,
beyond the paper, which claims its policy applies to any codec with a quality knob): level v
in 1..6 sends the current frame as a JPEG with ``codec/jpeg.py: DYNAMIC_PALETTE[v - 1]``, 0
sends nothing, and the robot is a ``jpeg`` one (``envs/image_link.py``). The observer sees the
same input as over the VQ link (the encoder's features of the true observation).

``StepResult.payload_bytes`` is what a step puts on the link: a VQ message of v bits per
feature is 8 features x v bits = v bytes, so a cost per byte is the paper's cost per bit per
feature; for JPEG it is the real encoded size.

``RemoteSystem.transmit_action`` is the same step for the action baselines
(``agents/observer.py: ActionObserver``): the message is the robot's action (1 bit, one byte on
the wire), the robot side applies it or repeats its last one (``agents/robot.py:
ActionReceiver``); the channel erases action messages as it does feature messages.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import torch

from dfc_ros.agents.estimator import Estimator, EstimatorRuntime
from dfc_ros.agents.robot import ActionReceiver, Robot, RobotRuntime, pick_actions
from dfc_ros.codec import jpeg, wire
from dfc_ros.codec.vqvae import EMBED_DIM, MAX_BITS, N_FEATURES, VQVAE, psnr
from dfc_ros.envs.erasure import Erasures
from dfc_ros.envs.image_link import ImageLink, ImageSetting
from dfc_ros.envs.remote_pomdp import CameraCartPole, FeatureLink


@dataclass
class StepResult:
    bits: np.ndarray  # codebook bits per feature sent this step (0 = none)
    delivered_bits: np.ndarray  # what reached the robot: ``bits``, or 0 where the channel erased it
    state: np.ndarray  # (N, 4) true state the observation showed
    action: np.ndarray  # robot action
    prob_right: np.ndarray  # robot's P(right)
    reward: np.ndarray  # control reward of the step
    terminated: np.ndarray
    truncated: np.ndarray
    psnr_db: np.ndarray | None  # robot-side reconstruction vs the observation (Level A)
    state_mse: np.ndarray | None  # robot-side estimate vs the true state, mean of 4 (Level B)
    payload_bytes: np.ndarray  # bytes sent this step (VQ: = bits; JPEG: the encoded size)
    payload_bits: np.ndarray | None = None  # bits sent this step where not 8 x payload_bytes (an action: 1)

    @property
    def done(self) -> np.ndarray:
        return self.terminated | self.truncated

    @property
    def message_bits(self) -> np.ndarray:
        """The paper's cost of the step: the payload bits sent (8 x v for a VQ message of v
        bits per feature, 8 x bytes for JPEG, 1 for an action message)."""
        return 8 * self.payload_bytes if self.payload_bits is None else self.payload_bits


# Reward per step of the episode (``train/observer.py``'s module doc); Level C's control reward has
# its own offset (+1, sim/cartpole.py: SURVIVAL_OFFSET), Level A's PSNR (~20-25 dB a step) is never near 0.
DEFAULT_SURVIVAL = {"A": 0.0, "B": 0.1, "C": 0.0}


def level_reward(level: str, res: StepResult, beta: float, survival: float = 0.0) -> np.ndarray:
    """The observer's reward of a step for ``level``: A = the robot-side PSNR (dB), B = -the
    robot-side estimate's state MSE, C = the robot's control reward; plus ``survival``, minus
    ``beta`` per payload byte (VQ: per bit per feature). Observer training
    (``train/observer.py``) and the Gymnasium environment (``envs/gym_env.py``) pay this."""
    if level == "A":
        quality = res.psnr_db
    elif level == "B":
        quality = None if res.state_mse is None else -res.state_mse
    else:
        quality = res.reward
    if quality is None:  # a system made without reconstruct (PSNR) or without an estimator (MSE)
        raise ValueError(f"the Level {level} reward needs a system that measures its quality")
    return quality + survival - beta * res.payload_bytes


class _ObservedEpisodes:
    """What both loops share: ``n`` camera episodes and the observer's encoder (``observe``)."""

    def __init__(self, n: int, seed: int, vqvae: VQVAE):
        self.n = n
        self.env = CameraCartPole(n, seed)
        self.vqvae = vqvae.eval()
        self.link = FeatureLink(vqvae, self.env.camera)  # the observer's encoder
        self._observed = False

    @torch.no_grad()
    def observe(self) -> torch.Tensor:
        self._z = self.link.encode_frames(self.env.prev_frame, self.env.frame)
        self._observed = True
        return self._z

    def _measured(self, measured: np.ndarray | None) -> np.ndarray:
        """The episodes whose PSNR ``transmit`` measures (default: all)."""
        return np.ones(self.n, bool) if measured is None else np.asarray(measured, bool)


class DecodedFrames:
    """The robot side's decoded images by message. A message (its codebook and 8 indices)
    always decodes to the same image, and coarse messages repeat a lot (a 1-bit message is one
    of 256), so the images of the last ``size`` distinct messages are kept (least recently
    used out) and only the others go through the decoder, in one batch. The same images as
    decoding every message, up to the decoder's float rounding at another batch size."""

    def __init__(self, vqvae: VQVAE, size: int = 256):
        self.vqvae, self.size = vqvae, size
        self._images: OrderedDict[bytes, torch.Tensor] = OrderedDict()
        self.hits = self.misses = 0

    @torch.no_grad()
    def decode(self, bits: torch.Tensor, idx: torch.Tensor, zq: torch.Tensor) -> torch.Tensor:
        """Messages of ``bits (K,)`` per feature with indices ``idx (K, F)`` and features ``zq
        (K, F * D)`` -> images ``(K, 2, H, W)``."""
        keys = [bytes([b]) + row.tobytes() for b, row in zip(bits.tolist(), idx.to(torch.int16).numpy())]
        missing = [k for k, key in enumerate(keys) if key not in self._images]
        if missing:
            new = self.vqvae.decode(zq[missing].reshape(len(missing), N_FEATURES, EMBED_DIM))
            for k, image in zip(missing, new):
                self._images[keys[k]] = image.clone()  # its own storage: a view would pin the whole batch
        self.misses += len(missing)
        self.hits += len(keys) - len(missing)
        out = torch.stack([self._images[key] for key in keys])
        for key in keys:
            self._images.move_to_end(key)
        while len(self._images) > self.size:
            self._images.popitem(last=False)
        return out


class RemoteSystem(_ObservedEpisodes):
    def __init__(self, n: int, seed: int, vqvae: VQVAE, robot: Robot, estimator: Estimator | None = None,
                 reconstruct: bool = False, robot_greedy: bool = True, loss: float | tuple[float, float] = 0.0):
        """``loss``: the erasure probability per message, or a range drawn per episode."""
        self.erasures = Erasures(loss, seed)  # checks ``loss`` first
        super().__init__(n, seed, vqvae)
        self.episode = np.arange(n)  # each slot's current episode id
        self._next_episode = n
        self.robot = RobotRuntime(robot, n, greedy=robot_greedy, seed=seed)
        self.action_receiver = ActionReceiver(n)  # the robot side of the action baselines
        self.estimator = EstimatorRuntime(estimator, n) if estimator is not None else None
        self.reconstruct = reconstruct
        self.recon: torch.Tensor | None = None
        self.decoded = DecodedFrames(vqvae) if reconstruct else None
        self._camera_images: torch.Tensor | None = None  # psnr_db's buffer, kept across steps
        # Each slot's last delivered message (codebook bits, indices) and whether its image lags
        # it (a message arrived while its PSNR was not measured): decoded when next measured.
        self._last_bits = torch.zeros(n, dtype=torch.long)
        self._last_idx = torch.zeros(n, N_FEATURES, dtype=torch.long)
        self._stale = np.zeros(n, bool)

    def _psnr(self, wanted: np.ndarray) -> np.ndarray:
        """PSNR of the robot side's images against the camera's observations, for the
        ``wanted`` episodes. The observations go into a buffer kept across steps, which then
        takes the differences: at 100 episodes the fresh 46 MB tensors of each step cost more
        than the arithmetic (docs/performance.md, "Training and evaluation speed")."""
        k = int(wanted.sum())
        if self._camera_images is None:
            self._camera_images = torch.empty(self.n, 2, *self.env.frame.shape[1:])
        target = self._camera_images[:k]
        everyone = k == self.n
        for channel, frames in enumerate((self.env.prev_frame, self.env.frame)):
            target[:, channel].copy_(torch.from_numpy(frames if everyone else frames[wanted]))
        target.mul_(1.0 / 255.0)
        assert self.recon is not None, "transmit() makes the robot side's images first"
        recon = self.recon if everyone else self.recon[torch.from_numpy(wanted)]
        return psnr(recon, target, overwrite_target=True).numpy()

    @torch.no_grad()
    def transmit(self, bits: np.ndarray, measured: np.ndarray | None = None) -> StepResult:
        """``measured``: the episodes whose PSNR is wanted this step (default all); the others'
        ``psnr_db`` is NaN and their robot-side image is only decoded the next time they are
        measured (evaluation leaves finished episodes out, and with ``psnr_every`` > 1 the
        steps not sampled)."""
        assert self._observed, "observe() first"
        sent = np.asarray(bits)
        delivered = sent
        if not self.erasures.lossless:
            delivered = np.where(self.erasures.erased(self.episode, self.env.t), 0, sent)
        bits_t = torch.as_tensor(delivered, dtype=torch.long)  # what the robot side gets
        idx, zq = self.link.quantize(self._z, bits_t)
        state = self.env.state.copy()
        action, prob_right, _ = self.robot.act(zq, bits_t)
        psnr_db = state_mse = None
        if self.reconstruct:
            # The robot side only decodes when something arrives; otherwise it keeps its image.
            if self.recon is None:
                self.recon = self.vqvae.decode(self.robot.receiver.held.reshape(self.n, 8, 8))
            wanted = self._measured(measured)
            got = bits_t > 0
            if got.any():
                self._last_bits[got] = bits_t[got]
                self._last_idx[got] = idx[got].long()
                self._stale |= got.numpy()
            refresh = self._stale & wanted
            if refresh.any():
                assert self.decoded is not None  # made with reconstruct=True
                r = torch.from_numpy(refresh)
                # The robot side's held features are its last delivered message's.
                self.recon[r] = self.decoded.decode(self._last_bits[r], self._last_idx[r],
                                                    self.robot.receiver.held[r])
                self._stale &= ~refresh
            psnr_db = np.full(self.n, np.nan)
            psnr_db[wanted] = self._psnr(wanted)
        if self.estimator is not None:
            est = self.estimator.estimate(self.robot.receiver).numpy()
            state_mse = ((est - state) ** 2).mean(1)
        reward, term, trunc = self.env.step(action)
        done = term | trunc
        if self.estimator is not None:
            self.estimator.acted(action, done)
        if done.any():
            self._number_episodes(done)
            mask = torch.as_tensor(done)
            self.robot.reset(mask)
            if self.estimator is not None:
                self.estimator.reset(mask)
            if self.recon is not None:
                self.recon[mask] = self.vqvae.decode(torch.zeros(int(mask.sum()), 8, 8))
                self._stale &= ~done
        self._observed = False
        return StepResult(sent, delivered, state, action, prob_right, reward, term, trunc, psnr_db, state_mse,
                          payload_bytes=sent.astype(np.float64))

    def _number_episodes(self, done: np.ndarray) -> None:
        """The slots whose episode just ended start the next free episode ids, in slot order."""
        k = int(done.sum())
        self.episode[done] = np.arange(self._next_episode, self._next_episode + k)
        self._next_episode += k

    def transmit_action(self, send: np.ndarray, action: np.ndarray) -> StepResult:
        """The step of the action baselines: ``send (N,)`` bool, a message carrying ``action
        (N,)`` goes out (read where ``send``); the channel may erase it; the robot side applies
        what arrives or repeats its last action (``ActionReceiver``). No features reach the robot
        side: ``psnr_db`` and ``state_mse`` are None. ``bits`` / ``delivered_bits`` are 1 where an
        action message was sent / arrived, ``payload_bytes`` its one byte, ``payload_bits`` its
        1 bit; ``prob_right`` is the applied action's (0 or 1: the robot side has no policy)."""
        assert self._observed, "observe() first"
        sent = np.asarray(send, bool)
        delivered = sent
        if not self.erasures.lossless:
            delivered = sent & ~self.erasures.erased(self.episode, self.env.t)
        state = self.env.state.copy()
        applied = self.action_receiver.act(delivered, action)
        reward, term, trunc = self.env.step(applied)
        done = term | trunc
        if done.any():
            self._number_episodes(done)
            self.action_receiver.reset(done)
        self._observed = False
        one = sent.astype(np.int64)
        return StepResult(one, delivered.astype(np.int64), state, applied, applied.astype(np.float64), reward, term,
                          trunc, None, None, payload_bytes=one * float(len(wire.pack_action(1))),
                          payload_bits=one * float(wire.ACTION_BITS))


class ImageRemoteSystem(_ObservedEpisodes):
    """``RemoteSystem``'s ``observe`` / ``transmit`` over the JPEG link (see the module doc).

    ``psnr_db`` is always measured (the robot-side decoded frame vs the camera frame: no extra
    decode); there is no Level B estimate and no channel loss."""

    def __init__(self, n: int, seed: int, vqvae: VQVAE, robot: Robot, robot_greedy: bool = True,
                 palette: tuple[ImageSetting, ...] = jpeg.DYNAMIC_PALETTE):
        if robot.spec.variant != "jpeg":
            raise ValueError(f"the JPEG link needs a 'jpeg' robot, got a {robot.spec.variant!r} one")
        if len(palette) != MAX_BITS:
            raise ValueError(f"the palette must have {MAX_BITS} settings (levels 1..{MAX_BITS}), got {len(palette)}")
        super().__init__(n, seed, vqvae)
        self.image_link = ImageLink(vqvae, n, self.env.camera.height, self.env.camera.width)
        self.robot = robot.eval()
        self.robot_greedy = robot_greedy
        self.palette = palette
        self.state = robot.net.initial_state(n)
        self.first = np.ones(n, bool)
        self.gen = torch.Generator().manual_seed(seed)

    @torch.no_grad()
    def transmit(self, bits: np.ndarray, measured: np.ndarray | None = None) -> StepResult:
        """``measured``: as ``RemoteSystem.transmit`` (every frame is still decoded: the robot
        acts on it; only the PSNR is left out, NaN)."""
        assert self._observed, "observe() first"
        sent = np.asarray(bits)
        frame = self.env.frame
        x = self.image_link.receive(frame, self.first, [self.palette[v - 1] if v > 0 else None for v in sent])
        logits, _value, self.state = self.robot.net.step(x, self.state)
        picked, probs = pick_actions(logits, self.robot_greedy, self.gen)
        action = picked.numpy()
        unit = 1.0 / 255.0
        wanted = self._measured(measured)
        psnr_db = np.full(self.n, np.nan)
        psnr_db[wanted] = psnr(torch.from_numpy(self.image_link.last[wanted]).float().mul_(unit),
                               torch.from_numpy(frame[wanted]).float().mul_(unit)).numpy()
        state = self.env.state.copy()
        reward, term, trunc = self.env.step(action)
        done = term | trunc
        keep = torch.as_tensor(~done).float().view(1, -1, 1)
        self.state = (self.state[0] * keep, self.state[1] * keep)
        self.first = done
        self._observed = False
        return StepResult(sent, sent, state, action, probs[:, 1].numpy(), reward, term, trunc, psnr_db, None,
                          payload_bytes=self.image_link.sizes.astype(np.float64))


def make_system(n: int, seed: int, vqvae: VQVAE, robot: Robot, estimator: Estimator | None = None,
                reconstruct: bool = False, loss: float | tuple[float, float] = 0.0) -> RemoteSystem | ImageRemoteSystem:
    """The loop for ``robot``: over the JPEG link for a ``jpeg`` robot (it has no state
    estimator and no loss model; PSNR is always measured), else over the VQ-VAE's."""
    if robot.spec.variant != "jpeg":
        return RemoteSystem(n, seed, vqvae, robot, estimator, reconstruct=reconstruct, loss=loss)
    if estimator is not None:
        raise ValueError("the JPEG link has no Level B estimate (the estimator reads VQ messages)")
    if Erasures(loss, seed).hi > 0:
        raise ValueError("the JPEG link has no channel loss model")
    return ImageRemoteSystem(n, seed, vqvae, robot)
