"""dfc observer node: camera -> VQ-VAE encoder -> codebook choice -> bit-packed Features.

Subscribes ``/dfc/sim_state`` (the true state, for the camera) and ``/dfc/action`` (the
robot's actions fed back into the policy's memory); publishes ``/dfc/features``.

Per non-final SimState (episode e, step t), in :class:`ObserverCore` (a plain class the
benchmark uses too):
1. render the frame with ``sim.render.DEFAULT_CAMERA``; the observation is the previous and
   the current frame (step 0 duplicates its frame, and the policy's memory is reset);
2. encode (VQ-VAE encoder, batch 1, ``torch.inference_mode``, one thread);
3. feedback: before choosing for step t the policy is told the robot's action for step t-1.
   That is the Action (e, t-1) from ``/dfc/action`` if it has already arrived, otherwise the
   action the SimState says was applied to reach step t (in lockstep the two are the same
   action by construction; the Action and the next SimState come from different writers, so
   either may arrive first);
4. choose the codebook bits v (``ObserverRuntime``, greedy by default, or a
   ``StaticObserver`` when ``static_bits`` >= 0), quantize with the 2**v-word codebook and
   ``wire.pack`` the 8 indices into v bytes;
5. publish Features(e, t, v, payload) stamped with the state's stamp. In ``lockstep`` mode a
   skipped step (v = 0) is an explicit message with an empty payload; in ``realtime`` mode it
   is silence (nothing is published), except at step 0: the robot never sees the state, so
   an episode's first message (empty if v = 0, no payload bits) is what tells it a new
   episode began (without it the robot stays silent until the first non-empty message and the
   sim falls back on deadline misses).
Final states (terminated / truncated) and the sim's interruption markers get no features: the
episode is over.

Episodes in flight (``parallel_episodes`` K > 1, lockstep; see ``sim_node``): one
``ObserverCore`` per lane (its own frames, feedback and policy memory; the encoder's weights
are shared), the state of episode e goes to lane ``e % K``.

Start-up gate (no fixed sleeps): the sim_state subscription is created only once the
features publisher has ``features_subscribers`` matched subscriptions (2: robot + recorder).
The robot only subscribes to features after its action publisher matched the sim, this
node and the recorder, so when the sim sees this node's subscription the whole chain is
ready (see ``sim_node``).
"""

from __future__ import annotations

# Network safety first: sets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST before rclpy loads.
from dfc_ros.nodes.common import ShutdownRequest  # isort: skip

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from dfc_ros.agents.observer import EstimateCopy, HeldCopy, Observer, ObserverRuntime, RobotReplica, StaticObserver
from dfc_ros.codec import wire
from dfc_ros.codec.vqvae import MAX_BITS, VQVAE, Encoder
from dfc_ros.nodes.launch import (
    ACK_TIMEOUT_PARAMETER,
    PARALLEL_EPISODES_PARAMETER,
    SampleWindow,
    declare_node_parameters,
    drain,
    percentiles,
    run_node_main,
    wire_size,
)
from dfc_ros.nodes.qos import TOPIC_ACTION, TOPIC_FEATURES, TOPIC_SIM_STATE, qos_profile
from dfc_ros.sim.render import DEFAULT_CAMERA, Camera

NODE_NAME = "dfc_observer"

PARAMETERS: dict[str, tuple[Any, str]] = {
    "mode": ("lockstep", "lockstep (skips are explicit 0-bit messages) | realtime (skips are silence)"),
    "level": ("C", "observer level A|B|C (picks the default model)"),
    "beta": (0.1, "observer cost per bit (picks the default model)"),
    "robot": ("robust", "robot variant the observer was trained with (picks the default model)"),
    "observer_path": ("", "observer checkpoint (default: models/observer_<level>_beta<beta>_<robot>)"),
    "vqvae_path": ("", "VQ-VAE checkpoint (default: the shipped one)"),
    "robot_path": ("", "robot checkpoint for an observer trained with a robot replica (default: the shipped robot_<robot>)"),
    "static_bits": (-1, "0..6: send this codebook every step (static baseline, no policy); -1 = policy"),
    "greedy": (True, "greedy policy (deterministic); false = sample with the seed"),
    "seed": (0, "policy sampling seed (only when not greedy)"),
    "fast_encoder": (True, "batch-1 encoder: first conv only where the frame differs from the background, "
                           "second as unfold+matmul (same weights)"),
    "features_subscribers": (2, "wait for this many /dfc/features subscribers (robot + recorder)"),
    "match_timeout_s": (60.0, "give up (exit 3) if the subscribers have not matched by then"),
    "parallel_episodes": PARALLEL_EPISODES_PARAMETER,
    "ack_timeout_s": ACK_TIMEOUT_PARAMETER,
    "stats_json": ("", "write statistics as JSON here on exit"),
}


class GridLayers:
    """The encoder's layers after the second conv (3x3 and 1x1 convs, ReLUs, residual blocks)
    on its small output grid, as matmuls on ``(positions, channels)`` matrices: a 3x3 conv
    gathers each position's 9 neighbours' rows (a zero row stands for the padding) and
    multiplies once. The same function as the modules up to float rounding; at 8 positions
    eager ``conv2d``'s per-call overhead is most of its cost (this layout is also the faster
    operand order for the matmul on this CPU)."""

    def __init__(self, layers: torch.nn.Module, height: int, width: int):
        self.positions = height * width
        pad = self.positions  # index of the zero row
        nb = torch.full((self.positions, 9), pad, dtype=torch.long)
        for i in range(height):
            for j in range(width):
                for k, (di, dj) in enumerate((a, b) for a in (-1, 0, 1) for b in (-1, 0, 1)):
                    if 0 <= i + di < height and 0 <= j + dj < width:
                        nb[i * width + j, k] = (i + di) * width + (j + dj)
        self.neighbours = nb
        self._neighbours_flat = nb.reshape(-1).contiguous()
        self._ext: dict[int, torch.Tensor] = {}  # per channel count: _gather's buffer
        self.ops = self._compile(layers)

    def _compile(self, m: torch.nn.Module) -> list:
        from dfc_ros.codec.vqvae import Residual

        if isinstance(m, torch.nn.Sequential):
            return [op for child in m for op in self._compile(child)]
        if isinstance(m, torch.nn.ReLU):
            return [torch.relu]
        if isinstance(m, Residual):
            block = self._compile(m.block)
            return [lambda x: x + self._run(block, x)]
        if isinstance(m, torch.nn.Conv2d) and m.stride == (1, 1) and m.groups == 1 and m.dilation == (1, 1):
            b = m.bias.detach().reshape(1, -1).contiguous()
            # (C_out, C, kh, kw) -> (kh * kw * C, C_out): row k * C + c = neighbour k's channel c
            w = m.weight.detach().permute(2, 3, 1, 0).reshape(-1, m.out_channels).contiguous()
            if m.kernel_size == (1, 1) and m.padding == (0, 0):
                return [lambda x: torch.addmm(b, x, w)]
            if m.kernel_size == (3, 3) and m.padding == (1, 1):
                return [lambda x: torch.addmm(b, self._gather(x), w)]
        raise ValueError(f"GridLayers cannot run {m}")

    def _gather(self, x: torch.Tensor) -> torch.Tensor:
        """``(P, C)`` -> ``(P, 9 * C)``: columns ``k * C .. k * C + C - 1`` = neighbour k."""
        ext = self._ext.get(x.shape[1])
        if ext is None:  # (P + 1, C): x and the zero row (the padding)
            ext = self._ext[x.shape[1]] = x.new_zeros(self.positions + 1, x.shape[1])
        ext[:self.positions].copy_(x)
        return torch.index_select(ext, 0, self._neighbours_flat).view(self.positions, -1)  # 2x faster than ext[nb]

    @staticmethod
    def _run(ops: list, x: torch.Tensor) -> torch.Tensor:
        for op in ops:
            x = op(x)
        return x

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """``(P, C)`` -> ``(P, C_out)``."""
        return self._run(self.ops, x)


class StepEncoder:
    """The VQ-VAE encoder for one observation, with the same weights.

    Identical to ``Encoder.forward`` up to float rounding (checked in tests), by these shortcuts:
    - the first conv's output is kept channels-last and zero-padded for the second conv
      (``(H + 2p, W + 2p, C)``), so the second conv's patches (64->128, 12x12, stride 10: a
      4.7 MB weight applied at only 8 output positions) are rows of one strided view, gathered
      by one copy and multiplied once; the layers after it run as ``GridLayers``;
    - with a ``background`` (the camera's uint8 frame without cart and pole) and the call's
      uint8 ``frames`` (the previous and current frame the observation was made of), the first
      conv runs only over the output cells whose receptive field sees a pixel that differs
      from the background: every other cell's output is the background's, computed once. Cart
      and pole cover a small part of the frame, so this skips most of the first conv (the
      changed pixels are found on the uint8 frames with numpy: ~10x cheaper than on tensors),
      and the crop's conv runs as one matmul over its patches, gathered by one strided view
      (unfold where a patch overhangs the frame; either is 2x+ faster than conv2d at this size);
    - likewise the second conv runs only at the output positions whose patch contains a changed
      cell of the first layer's output; the others keep the background's output (cart and pole
      touch 2-4 of the 8 positions, and this layer is the encoder's costliest). At those, being
      linear, it adds to the background's output the kernel applied to the first layer's
      change over the changed rows and columns only (a 12 x 5 block of the 22 x 42 cells,
      typically), so it reads that part of the weight, not all 4.7 MB.
    """

    def __init__(self, encoder: Encoder, background: np.ndarray | None = None):
        net = encoder.net
        self.conv1: torch.nn.Conv2d = net[0]
        conv2: torch.nn.Conv2d = net[2]
        self.w1t = self.conv1.weight.detach().reshape(self.conv1.out_channels, -1).t().contiguous()
        self.b1 = self.conv1.bias.detach().reshape(1, -1).contiguous()
        # (kh * kw * C, out) in the channels-last patch order (row, column, channel)
        self.w2t = conv2.weight.detach().permute(2, 3, 1, 0).reshape(-1, conv2.out_channels).contiguous()
        self.b2 = conv2.bias.detach().reshape(1, -1).contiguous()
        self.k2, self.s2, self.p2 = conv2.kernel_size, conv2.stride, conv2.padding
        self.rest_layers = net[4:]
        self.rest: dict[tuple[int, int], GridLayers] = {}  # per grid size (set by the camera)
        self.background = background
        if background is not None:
            bg = torch.from_numpy(background).float().mul_(1.0 / 255.0)
            with torch.inference_mode():
                self.h_background = self._padded(torch.relu(self.conv1(torch.stack([bg, bg])[None])))
                self.h2_background_linear = self._second_conv(self.h_background)  # before its ReLU
                self.h2_background = torch.relu(self.h2_background_linear)

    def _padded(self, h: torch.Tensor) -> torch.Tensor:
        """``(1, C, H, W)`` -> channels-last with the second conv's zero padding."""
        (ph, pw) = self.p2
        return F.pad(h, (pw, pw, ph, ph))[0].permute(1, 2, 0).contiguous()

    def _first_layer(self, obs: torch.Tensor, frames: tuple[np.ndarray, np.ndarray] | None
                     ) -> tuple[torch.Tensor, tuple[int, int, int, int] | None]:
        """The first conv + ReLU as ``(H + 2p, W + 2p, C)`` (see the class doc), and the rows
        and columns (first, last, in that padded array) that can differ from the background's;
        None: all of them; an empty range (first > last): none."""
        if self.background is None or frames is None:
            return self._padded(torch.relu(self.conv1(obs))), None
        changed = (frames[0] != self.background) | (frames[1] != self.background)
        rows, cols = np.flatnonzero(changed.any(1)), np.flatnonzero(changed.any(0))
        if len(rows) == 0:
            return self.h_background, (0, -1, 0, -1)
        (kh, kw), (sh, sw), (ph, pw) = self.conv1.kernel_size, self.conv1.stride, self.conv1.padding
        oh, ow = self.h_background.shape[0] - 2 * self.p2[0], self.h_background.shape[1] - 2 * self.p2[1]
        h_in, w_in = obs.shape[-2:]
        # output cell i sees input rows [s i - p, s i - p + k - 1]
        i0, i1 = max(0, -(-(int(rows[0]) + ph - kh + 1) // sh)), min(oh - 1, (int(rows[-1]) + ph) // sh)
        j0, j1 = max(0, -(-(int(cols[0]) + pw - kw + 1) // sw)), min(ow - 1, (int(cols[-1]) + pw) // sw)
        r0, r1 = sh * i0 - ph, sh * i1 - ph + kh  # input rows (exclusive end), may overhang the frame
        c0, c1 = sw * j0 - pw, sw * j1 - pw + kw
        if r0 >= 0 and c0 >= 0 and r1 <= h_in and c1 <= w_in:  # the patches as one strided view: 2.6x faster than unfold
            st = obs.stride()
            cells = obs.as_strided((i1 - i0 + 1, j1 - j0 + 1, obs.shape[1], kh, kw),
                                   (st[2] * sh, st[3] * sw, st[1], st[2], st[3]),
                                   obs.storage_offset() + r0 * st[2] + c0 * st[3]).reshape(-1, self.w1t.shape[0])
        else:  # a patch overhangs the frame: pad the crop
            crop = obs[:, :, max(r0, 0):min(r1, h_in), max(c0, 0):min(c1, w_in)]
            crop = F.pad(crop, (max(-c0, 0), max(c1 - w_in, 0), max(-r0, 0), max(r1 - h_in, 0)))
            cells = F.unfold(crop, (kh, kw), stride=(sh, sw))[0].t()  # (cells, C*kh*kw): faster than conv2d here
        h = self.h_background.clone()
        (qh, qw) = self.p2
        h[qh + i0:qh + i1 + 1, qw + j0:qw + j1 + 1] = torch.relu(torch.addmm(self.b1, cells, self.w1t)).reshape(
            i1 - i0 + 1, j1 - j0 + 1, -1)
        return h, (qh + i0, qh + i1, qw + j0, qw + j1)

    def _second_conv(self, h: torch.Tensor) -> torch.Tensor:
        """The second conv (no ReLU) at every output position of the padded channels-last ``h``:
        ``(positions, C)``, its patches gathered by one strided view."""
        (kh, kw), (sh, sw) = self.k2, self.s2
        hp, wp, c = h.shape
        patches = h.as_strided(((hp - kh) // sh + 1, (wp - kw) // sw + 1, kh, kw * c), (sh * wp * c, sw * c, wp * c, 1))
        return torch.addmm(self.b2, patches.reshape(-1, kh * kw * c), self.w2t)

    def _second_layer(self, h: torch.Tensor, changed: tuple[int, int, int, int] | None = None
                      ) -> tuple[torch.Tensor, tuple[int, int]]:
        """The second conv + ReLU as ``(positions, C)`` from the padded channels-last ``h``,
        and its grid (rows, columns). ``changed``: the rows and columns of ``h`` that may
        differ from the background's (see ``_first_layer``); the positions whose patch misses
        them keep the background's output."""
        (kh, kw), (sh, sw) = self.k2, self.s2
        hp, wp, c = h.shape
        oh, ow = (hp - kh) // sh + 1, (wp - kw) // sw + 1
        if changed is None:
            return torch.relu(self._second_conv(h)), (oh, ow)
        r0, r1, c0, c1 = changed
        # output position i reads rows [s i, s i + k - 1]
        i0, i1 = max(0, -(-(r0 - kh + 1) // sh)), min(oh - 1, r1 // sh)
        j0, j1 = max(0, -(-(c0 - kw + 1) // sw)), min(ow - 1, c1 // sw)
        if i0 > i1 or j0 > j1:
            return self.h2_background, (oh, ow)
        # Linear: background output + the kernel over (h - background) in the changed block
        # inside this position's patch; one bmm whose batch is the block's kernel rows.
        out = self.h2_background.clone()
        grid = out.view(oh, ow, -1)
        linear = self.h2_background_linear.view(oh, ow, -1)
        diff = h[r0:r1 + 1, c0:c1 + 1] - self.h_background[r0:r1 + 1, c0:c1 + 1]
        w = self.w2t.view(kh, kw * c, -1)  # per kernel row
        for i in range(i0, i1 + 1):
            ra, rb = max(r0, sh * i), min(r1, sh * i + kh - 1)
            for j in range(j0, j1 + 1):
                ca, cb = max(c0, sw * j), min(c1, sw * j + kw - 1)
                part = diff[ra - r0:rb - r0 + 1, ca - c0:cb - c0 + 1].reshape(rb - ra + 1, 1, -1)
                wpart = w[ra - sh * i:rb - sh * i + 1, (ca - sw * j) * c:(cb - sw * j + 1) * c]
                torch.add(linear[i, j], torch.bmm(part, wpart).sum(0)[0], out=grid[i, j]).relu_()
        return out, (oh, ow)

    def __call__(self, obs: torch.Tensor, frames: tuple[np.ndarray, np.ndarray] | None = None) -> torch.Tensor:
        """``obs (1, 2, H, W)`` -> features ``(1, F, D)``; ``frames``: the uint8 frames of ``obs``."""
        h2, grid = self._second_layer(*self._first_layer(obs, frames))
        rest = self.rest.get(grid)
        if rest is None:
            rest = self.rest[grid] = GridLayers(self.rest_layers, *grid)
        return rest(h2).unsqueeze(0)


class ObserverCore:
    """Observer-side per-step logic (render, encode, feedback, choose, quantize, pack)."""

    def __init__(self, vqvae: VQVAE, policy: ObserverRuntime | StaticObserver,
                 camera: Camera = DEFAULT_CAMERA, fast_encoder: bool = True,
                 encoder: StepEncoder | None = None):
        """``encoder``: a ``StepEncoder`` to share (another lane's); default: a new one."""
        self.vqvae = vqvae.eval()
        self.policy = policy
        self.camera = camera
        if encoder is None and fast_encoder:
            encoder = StepEncoder(vqvae.encoder, camera.background())
        self.encoder = encoder
        self.obs = torch.zeros(1, 2, camera.height, camera.width)
        self._obs_np = self.obs.numpy()
        self.prev = np.zeros((camera.height, camera.width), np.uint8)
        self.cur = np.zeros_like(self.prev)
        self._state = np.zeros(4)
        self._scale = np.float32(1.0 / 255.0)
        self._action = np.zeros(1, dtype=np.int64)
        self.episode: int | None = None
        self.feedback: dict[tuple[int, int], int] = {}
        self.feedback_from_topic = 0
        self.feedback_from_state = 0
        self.bits_hist = np.zeros(MAX_BITS + 1, dtype=np.int64)

    def robot_acted(self, episode: int, step: int, action: int) -> None:
        """An Action message from the robot (feedback for the next step's choice)."""
        self.feedback[(episode, step)] = action

    @torch.inference_mode()
    def step(self, episode: int, step: int, x: float, theta: float, applied_action: int) -> tuple[int, bytes]:
        """One non-final state -> (codebook bits v, payload of v bytes)."""
        self._state[0], self._state[2] = x, theta
        if step == 0 or episode != self.episode:
            self.policy.reset()
            self.episode = episode
            self.camera.render(self._state, self.cur)
            np.copyto(self.prev, self.cur)
            self.feedback.clear()
        else:
            a = self.feedback.pop((episode, step - 1), None)
            if a is None:
                a = applied_action
                self.feedback_from_state += 1
            else:
                self.feedback_from_topic += 1
            self._action[0] = a
            self.policy.robot_acted(self._action)
            if len(self.feedback) > 4:  # drop feedback for steps already past
                for key in [k for k in self.feedback if k < (episode, step)]:
                    del self.feedback[key]
            self.prev, self.cur = self.cur, self.prev
            self.camera.render(self._state, self.cur)
        np.multiply(self.prev, self._scale, out=self._obs_np[0, 0])
        np.multiply(self.cur, self._scale, out=self._obs_np[0, 1])
        z = self.encoder(self.obs, (self.prev, self.cur)) if self.encoder is not None else self.vqvae.encode(self.obs)
        bits = int(self.policy.choose(z)[0])
        payload = b""
        if bits:
            idx = self.vqvae.codebook(bits).indices(z)[0].numpy()
            payload = wire.pack(idx, bits)
        self.bits_hist[bits] += 1
        return bits, payload


def load_models(level: str, beta: float, robot: str, vqvae_path: str | Path | None,
                observer_path: str | Path | None, static_bits: int, greedy: bool = True,
                seed: int = 0, robot_path: str | Path | None = None
                ) -> tuple[VQVAE, ObserverRuntime | StaticObserver, dict[str, Any]]:
    """The VQ-VAE and the codebook policy; empty paths mean the shipped defaults. An observer
    trained with a robot replica also loads the robot it predicts; one trained with distortion
    inputs keeps a copy of the features the robot holds; one with estimate inputs loads the
    estimators it was trained with (``EstimateCopy.for_observer``)."""
    from dfc_ros import checkpoint, models_registry

    vq_p = models_registry.require(vqvae_path or models_registry.vqvae_path(), "VQ-VAE")
    vq = VQVAE()
    checkpoint.load(vq, vq_p)
    info: dict[str, Any] = {"vqvae": str(vq_p)}
    if static_bits >= 0:
        policy: ObserverRuntime | StaticObserver = StaticObserver(int(static_bits))
        info["observer"] = f"static {int(static_bits)} bits"
    else:
        ob_p = models_registry.require(
            observer_path or models_registry.observer_path(level, beta, robot),
            f"observer (level {level}, beta {beta:g}, robot {robot})")
        observer = Observer.load(ob_p)
        if observer.spec.robot not in models_registry.ROBOT_VARIANTS:
            raise checkpoint.CheckpointError(f"{ob_p} chooses for a {observer.spec.robot!r} robot (not the VQ link's "
                                  f"{' / '.join(models_registry.ROBOT_VARIANTS)}): evaluate it with `dfc eval`")
        from dfc_ros.envs.remote_pomdp import FeatureLink

        link = FeatureLink(vq) if observer.spec.replica or observer.spec.estimate else None  # what their copies quantize with
        replica = None
        if observer.spec.replica:
            from dfc_ros.agents.robot import Robot

            rb_p = models_registry.require(robot_path or models_registry.robot_path(observer.spec.robot),
                                           f"robot {observer.spec.robot} (the observer's replica)")
            replica = RobotReplica(Robot.load(rb_p), link, 1)
            info["replica_robot"] = str(rb_p)
        held = HeldCopy(vq, 1) if observer.spec.distortion else None
        estimate = EstimateCopy.for_observer(ob_p, link, 1) if observer.spec.estimate else None
        policy = ObserverRuntime(observer, 1, greedy=greedy, seed=seed, replica=replica, fused=True, held=held,
                                 estimate=estimate)
        info["observer"] = str(ob_p)
    return vq.eval(), policy, info


def _make_node_class() -> type:
    from rclpy.node import Node
    from rclpy.serialization import deserialize_message, serialize_message

    from dfc_msgs.msg import Action, Features, SimState
    from dfc_ros.bag.traffic import TrafficCounter

    class ObserverNode(Node):
        """Thin ROS shell over :class:`ObserverCore` (see the module doc)."""

        def __init__(self, parameter_overrides: list[Any] | None = None,
                     stop: ShutdownRequest | None = None) -> None:
            super().__init__(NODE_NAME, parameter_overrides=parameter_overrides or [],
                             start_parameter_services=False)
            p = declare_node_parameters(self, PARAMETERS)
            self.stop = stop or ShutdownRequest()
            self.exit_code = 0
            self.exit_reason: str | None = None
            torch.set_num_threads(1)
            vq, policy, self.model_info = load_models(
                str(p["level"]), float(p["beta"]), str(p["robot"]), p["vqvae_path"], p["observer_path"],
                int(p["static_bits"]), bool(p["greedy"]), int(p["seed"]), p["robot_path"])
            first = ObserverCore(vq, policy, fast_encoder=bool(p["fast_encoder"]))
            self.cores = [first] + [ObserverCore(vq, policy.spawn(int(p["seed"]) + j), encoder=first.encoder,
                                                 fast_encoder=bool(p["fast_encoder"]))
                                    for j in range(1, self.parallel_episodes)]
            self.want_subs = int(p["features_subscribers"])
            self.match_timeout_s = float(p["match_timeout_s"])

            self.traffic = TrafficCounter()
            self.received = TrafficCounter()
            self.core_s = SampleWindow()  # render + encode + policy + quantize + pack
            self.callback_s = SampleWindow()  # the whole callback (deserialize .. publish)
            self.decisions = 0
            self.sum_bits = 0
            self.final_states = 0
            self._msg = Features()
            self._serialize = serialize_message
            self._deserialize = deserialize_message
            self._state_type = SimState
            self._action_type = Action
            self._qos = qos_profile()
            self.features_pub = self.create_publisher(Features, TOPIC_FEATURES, self._qos)
            self.action_sub = self.create_subscription(Action, TOPIC_ACTION, self._on_action, self._qos, raw=True)
            self.state_sub = None
            self._created = time.monotonic()
            self.matched_after_s: float | None = None
            self._match_timer = self.create_timer(0.01, self._check_matched)
            self.get_logger().info(
                f"{self.mode} mode, observer {self.model_info['observer']}; waiting for "
                f"{self.want_subs} features subscribers"
            )

        def _check_matched(self) -> None:
            subs = self.features_pub.get_subscription_count()
            if subs >= self.want_subs:
                self._match_timer.cancel()
                self.destroy_timer(self._match_timer)
                self.matched_after_s = time.monotonic() - self._created
                self.state_sub = self.create_subscription(
                    self._state_type, TOPIC_SIM_STATE, self._on_state, self._qos, raw=True)
                self.get_logger().info(f"{subs} features subscribers matched; listening to {TOPIC_SIM_STATE}")
            elif time.monotonic() - self._created > self.match_timeout_s:
                self._match_timer.cancel()
                self.exit_code = 3
                self.exit_reason = (f"/dfc/features subscribers did not match within "
                                    f"{self.match_timeout_s:g} s ({subs}/{self.want_subs})")
                self.get_logger().error(self.exit_reason)
                self.stop.set()

        def _on_action(self, data: bytes) -> None:
            self.received.add(TOPIC_ACTION, wire_size(data))
            m = self._deserialize(data, self._action_type)
            self.cores[m.episode % self.parallel_episodes].robot_acted(int(m.episode), int(m.step), int(m.action))

        def _on_state(self, data: bytes) -> None:
            t0 = time.perf_counter()
            self.received.add(TOPIC_SIM_STATE, wire_size(data))
            s = self._deserialize(data, self._state_type)
            if s.terminated or s.truncated or s.interrupted:
                self.final_states += 1
                return
            t1 = time.perf_counter()
            core = self.cores[s.episode % self.parallel_episodes]
            bits, payload = core.step(int(s.episode), int(s.step), s.x, s.theta, int(s.action))
            self.core_s.append(time.perf_counter() - t1)
            self.decisions += 1
            self.sum_bits += bits
            if bits or self.mode == "lockstep" or s.step == 0:
                m = self._msg
                m.header.stamp = s.header.stamp
                m.episode, m.step, m.codebook_bits = s.episode, s.step, bits
                m.payload = payload
                out = self._serialize(m)
                self.features_pub.publish(out)
                self.traffic.add_features(TOPIC_FEATURES, wire_size(out), bits)
            self.callback_s.append(time.perf_counter() - t0)

        # -- process contract (launch.run_node_main) ------------------------------------
        def finished(self) -> bool:
            return False

        def finalize(self) -> bool | None:
            """Wait until the last messages reached every subscriber (see ``ack_timeout_s``)."""
            return drain(self.features_pub, self.ack_timeout_s)

        def stats(self) -> dict[str, Any]:
            return {
                "node": NODE_NAME,
                "mode": self.mode,
                "models": self.model_info,
                "decisions": self.decisions,
                "sum_codebook_bits": self.sum_bits,
                "avg_bits_per_feature": self.sum_bits / self.decisions if self.decisions else 0.0,
                "parallel_episodes": self.parallel_episodes,
                "bits_histogram": sum(c.bits_hist for c in self.cores).tolist(),
                "final_states": self.final_states,
                "feedback_from_action_topic": sum(c.feedback_from_topic for c in self.cores),
                "feedback_from_sim_state": sum(c.feedback_from_state for c in self.cores),
                "compute_ms": percentiles(1e3 * self.core_s.values()),
                "callback_ms": percentiles(1e3 * self.callback_s.values()),
                "matched_after_s": self.matched_after_s,
                "exit_reason": self.exit_reason,
                "sent": self.traffic.as_dict(),
                "received": self.received.as_dict(),
            }

    return ObserverNode


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``dfc-observer``."""
    return run_node_main("dfc-observer", __doc__, PARAMETERS, argv, lambda o, s: _make_node_class()(o, s))


if __name__ == "__main__":
    raise SystemExit(main())
