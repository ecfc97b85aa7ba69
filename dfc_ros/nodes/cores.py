"""The per-step cores of the observer, robot and channel nodes, without ROS.

Plain classes the nodes call once per message, and that the benchmarks, ``dfc replay-robot``
and the tests call too, so the deployed system and the measured one are the same code.
Importing this module does not import rclpy.

- :class:`ObserverCore`: render, encode, feedback, choose, quantize, pack (``observer_node``);
- :class:`RobotCore`: validate, unpack, look up, act, and the real-time provisional silence
  actions and their revision (``robot_node``); :func:`features_cdr_problem` checks raw CDR;
- :class:`SimCore`: the episodes, lanes and action rules of the sim (``sim_node``);
- :class:`ChannelCore`: the relay's erasure and delay draws (``channel_node``).
"""

from __future__ import annotations

import os
import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dfc_ros.agents.observer import (
    EstimateCopy,
    HeldCopy,
    Observer,
    ObserverRuntime,
    RobotReplica,
    StaticObserver,
)
from dfc_ros.agents.robot import FEATURE_DIM, Robot, RobotRuntime
from dfc_ros.codec import wire
from dfc_ros.codec.fast_encoder import StepEncoder
from dfc_ros.codec.vqvae import MAX_BITS, VQVAE, load_vqvae
from dfc_ros.envs.erasure import Erasures
from dfc_ros.nodes.auth import TAG_BYTES
from dfc_ros.nodes.process import SampleWindow, percentiles
from dfc_ros.sim import cartpole
from dfc_ros.sim.cartpole import MAX_STEPS
from dfc_ros.sim.render import DEFAULT_CAMERA, Camera

# SimState.action_codebook_bits when the sim does not know what the applied action was computed
# from (step 0, an interruption marker, a real-time fallback action).
UNKNOWN_BITS = 255

# -- observer ---------------------------------------------------------------------------------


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
        # (episode, step) -> (stamp ns, action, codebook bits it was computed from)
        self.feedback: dict[tuple[int, int], tuple[int, int, int]] = {}
        self.feedback_from_topic = 0
        self.feedback_from_state = 0
        self.feedback_unknown = 0  # steps whose received bits no feedback told (taken as delivered)
        self.lost_messages = 0  # steps the robot reported receiving other than what was sent
        self._received = np.zeros(1, dtype=np.int64)
        self._last_bits = 0
        self.bits_hist = np.zeros(MAX_BITS + 1, dtype=np.int64)
        # admit_state(): the last state stepped on, its stamp, when; sim restarts recognised.
        self.last_state: tuple[int, int] | None = None
        self.last_state_stamp_ns = 0
        self.last_state_t = 0.0
        self.restarts = 0

    @torch.inference_mode()  # as step(): its tensors are inference tensors, reset() updates them
    def warm_up(self) -> None:
        """One step on an empty scene, then forget it: the first real step (real time: within
        its 20 ms) does not pay for first-call allocations and cold caches."""
        self.step(-1, 0, 0.0, 0.0, -1, UNKNOWN_BITS)
        self.policy.reset()
        self.episode = None
        self.bits_hist[:] = 0

    def robot_acted(self, episode: int, step: int, action: int, stamp_ns: int = 0,
                    bits: int = UNKNOWN_BITS) -> None:
        """An Action message from the robot (feedback for the next step's choice: the action
        and the codebook ``bits`` it reports it received). Of several for one step (real time:
        a provisional action and its revision) the latest by the robot's stamp counts, so a
        late copy of an older one (a replay) changes nothing."""
        old = self.feedback.get((episode, step))
        if old is None or stamp_ns >= old[0]:
            self.feedback[(episode, step)] = (stamp_ns, action, bits)

    def admit_state(self, episode: int, step: int, stamp_ns: int, now: float,
                    restart_gap_s: float | None = None) -> tuple[str, str] | None:
        """Whether a non-final state may be stepped on: ``(kind, message)`` if not, else None
        (and it counts as handled). Per lane the states come in (episode, step) order; a state
        not after the last one handled is a duplicate or a replay (``out_of_order``, or
        ``stale_episode`` for an older episode) unless it is the step 0 of a restarted sim: a
        stamp (the sim's clock) later than the last handled state's, or, with
        ``restart_gap_s``, nothing handled for that long (counted in ``restarts``)."""
        last = self.last_state
        if last is not None and (episode, step) <= last:
            gap_over = restart_gap_s is not None and now - self.last_state_t >= restart_gap_s
            if step != 0 or not (stamp_ns > self.last_state_stamp_ns or gap_over):
                if episode < last[0]:
                    return "stale_episode", f"episode {episode} older than the current episode {last[0]}"
                return "out_of_order", f"step {step} of episode {episode} not after the last handled step {last[1]}"
            self.restarts += 1
        self.last_state, self.last_state_stamp_ns, self.last_state_t = (episode, step), stamp_ns, now
        return None

    @torch.inference_mode()
    def step(self, episode: int, step: int, x: float, theta: float, applied_action: int,
             applied_bits: int = UNKNOWN_BITS) -> tuple[int, bytes]:
        """One non-final state -> (codebook bits v, payload of v bytes). ``applied_action`` /
        ``applied_bits``: what the state says reached it (the feedback if the Action is late)."""
        self._state[0], self._state[2] = x, theta
        if step == 0 or episode != self.episode:
            self.policy.reset()
            self.episode = episode
            self.camera.render(self._state, self.cur)
            np.copyto(self.prev, self.cur)
            self.feedback.clear()
        else:
            fed = self.feedback.pop((episode, step - 1), None)
            if fed is None:
                a, got = applied_action, applied_bits
                self.feedback_from_state += 1
            else:
                _, a, got = fed
                self.feedback_from_topic += 1
            self._action[0] = a
            if got == UNKNOWN_BITS:  # assume it arrived (real time: a late Action and a fallback state)
                self.feedback_unknown += 1
                self.policy.robot_acted(self._action)
            else:
                self._received[0] = got
                self.lost_messages += got != self._last_bits
                self.policy.robot_acted(self._action, self._received)
            if len(self.feedback) > 4:  # drop feedback for steps already past
                for key in [k for k in self.feedback if k < (episode, step)]:
                    del self.feedback[key]
            self.prev, self.cur = self.cur, self.prev
            self.camera.render(self._state, self.cur)
        np.multiply(self.prev, self._scale, out=self._obs_np[0, 0])
        np.multiply(self.cur, self._scale, out=self._obs_np[0, 1])
        z = self.encoder(self.obs, (self.prev, self.cur)) if self.encoder is not None else self.vqvae.encode(self.obs)
        bits = int(self.policy.choose(z)[0])
        self._last_bits = bits
        payload = b""
        if bits:
            idx = self.vqvae.codebook(bits).indices(z)[0].numpy()
            payload = wire.pack(idx, bits)
        self.bits_hist[bits] += 1
        return bits, payload


def load_observer_models(level: str, beta: float, robot: str, vqvae_path: str | Path | None,
                observer_path: str | Path | None, static_bits: int, greedy: bool = True,
                seed: int = 0, robot_path: str | Path | None = None
                ) -> tuple[VQVAE, ObserverRuntime | StaticObserver, dict[str, Any]]:
    """The VQ-VAE and the codebook policy; empty paths mean the shipped defaults. An observer
    trained with a robot replica also loads the robot it predicts; one trained with distortion
    inputs keeps a copy of the features the robot holds; one with estimate inputs loads the
    estimators it was trained with (``EstimateCopy.for_observer``)."""
    from dfc_ros import checkpoint, models_registry

    vq_p = models_registry.require(vqvae_path or models_registry.vqvae_path(), "VQ-VAE")
    vq = load_vqvae(vq_p)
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

        link = FeatureLink(vq)  # what the replica's and the estimate copy's what-ifs quantize with
        replica = None
        if observer.spec.replica:
            from dfc_ros.agents.robot import Robot

            rb_p = models_registry.require(robot_path or models_registry.robot_path(observer.spec.robot),
                                           f"robot {observer.spec.robot} (the observer's replica)")
            replica = RobotReplica(Robot.load(rb_p), link, 1, fused=True)
            info["replica_robot"] = str(rb_p)
        held = HeldCopy(vq, 1) if observer.spec.distortion else None
        estimate = EstimateCopy.for_observer(ob_p, link, 1) if observer.spec.estimate else None
        policy = ObserverRuntime(observer, 1, greedy=greedy, seed=seed, replica=replica, fused=True, held=held,
                                 estimate=estimate)
        info["observer"] = str(ob_p)
    return vq.eval(), policy, info


# -- robot ------------------------------------------------------------------------------------


def features_cdr_problem(data: bytes) -> str | None:
    """Why serialized Features bytes cannot be a Features message, or None (not a full
    check: the deserializer still decides). Catches a message too short for its header, or a
    frame_id / payload length pointing past its end, before the C deserializer sees it:
    that one prints an unthrottled line to stderr per such message, bypassing the logger.

    Layout (plain CDR, 4-byte encapsulation header, alignment from after it): stamp (8),
    frame_id (uint32 length L + L bytes), pad to 4, episode, step (uint32), codebook_bits
    (uint8), pad to 4, payload (uint32 length N + N bytes), tag (8 bytes, no padding before it;
    ``nodes/auth.py`` walks the same layout to find it).
    """
    n = len(data)
    if n < 16:
        return f"{n} bytes: shorter than a Features header"
    if data[1] not in (0, 1):  # not plain CDR big/little endian: the deserializer decides
        return None
    order = "<" if data[1] == 1 else ">"
    body = n - 4
    (strlen,) = struct.unpack_from(order + "I", data, 12)
    pos = 12 + strlen
    if pos > body:
        return f"frame_id length {strlen} exceeds the {n}-byte message"
    pos += -pos % 4
    q = pos + 9
    q += -q % 4
    if q + 4 > body:
        return f"{n} bytes: too short for episode, step, bits and payload length"
    (plen,) = struct.unpack_from(order + "I", data, 4 + q)
    if q + 4 + plen > body:
        return f"payload length {plen} exceeds the {n}-byte message"
    if q + 4 + plen + TAG_BYTES > body:
        return f"{n} bytes: too short for the {TAG_BYTES}-byte tag after the payload"
    return None


@dataclass(frozen=True)
class RobotStep:
    """One action of the robot."""

    episode: int
    step: int
    action: int
    prob_right: float
    value: float
    codebook_bits: int


class RobotCore:
    """Robot-side per-step logic: validate, unpack, look up, act. No ROS, no allocation-heavy
    work per step (codebooks are copied once; bit widths are preallocated tensors)."""

    def __init__(self, vqvae: VQVAE, robot: Robot, greedy: bool = True, seed: int = 0,
                 max_steps: int = MAX_STEPS, restart_gap_s: float | None = 2.0):
        self.restart_gap_s = restart_gap_s
        self.last_valid_t: float | None = None  # time.monotonic() of the last accepted message
        self.last_valid_stamp_ns = 0  # header stamp of the last accepted message
        self.restarts = 0  # sim restarts recognised (see reason())
        self.runtime = RobotRuntime(robot.eval(), 1, greedy=greedy, seed=seed, fused=True)
        # (2**v, D) codeword tables, index 0 unused (no transmission).
        self.tables: list[torch.Tensor | None] = [None] + [
            vqvae.codebook(v).embedding.detach().clone() for v in range(1, MAX_BITS + 1)
        ]
        self.bits_t = [torch.tensor([v], dtype=torch.long) for v in range(MAX_BITS + 1)]
        self.zero = torch.zeros(1, FEATURE_DIM)
        self.max_steps = max_steps
        self.episode: int | None = None
        self.last_step = -1  # the last step acted for (on a message or on silence)
        self.last_message_step = -1  # the last step acted for on a message
        # Memory after the last message (LSTM state, held features, bits, AoI, last action): where a
        # message for a step already acted on in silence takes the robot back to.
        self._after_message: tuple[Any, ...] | None = None
        self.bridged_steps = 0  # "no transmission" steps inserted for gaps
        self.revised_steps = 0  # messages for steps already acted on in silence (real time)
        self.episodes_seen = 0

    @torch.inference_mode()
    def warm_up(self) -> None:
        """One silent step, then forget it (see ``ObserverCore.warm_up``)."""
        self.receive(-1, 0, 0, b"")
        self.runtime.reset()
        self.episode, self.last_step, self.last_message_step, self._after_message = None, -1, -1, None
        self.episodes_seen = 0

    def check_restart(self, episode: int, step: int, stamp_ns: int, now: float) -> bool:
        """A restarted sim numbers its episodes from 0 again. A message that would be stale or
        out of order is taken as the start of a new run (memory reset, counted in
        ``restarts``) when it is step 0 and either its stamp (the sim's wall clock) is later
        than that of the last accepted message -- a delayed or duplicated old message carries
        an older stamp -- or nothing was accepted for ``restart_gap_s`` (a sim whose clock is
        behind, e.g. a replayed bag; None: never on a gap alone, as with authentication on,
        where the stamp is tagged but a replayed step 0 could come after any gap)."""
        if (self.episode is None or step != 0 or self.last_valid_t is None
                or (episode, step) > (self.episode, self.last_message_step)):
            return False
        gap_over = self.restart_gap_s is not None and now - self.last_valid_t >= self.restart_gap_s
        if stamp_ns <= self.last_valid_stamp_ns and not gap_over:
            return False
        self.restarts += 1
        self.episode = None  # the next receive() begins the new run's episode
        self.last_step = self.last_message_step = -1
        return True

    def reason(self, episode: int, step: int, bits: int, payload_len: int) -> tuple[str, str] | None:
        """``(kind, message)`` if the message must be rejected, else None."""
        if not 0 <= bits <= MAX_BITS:
            return "bits_out_of_range", f"codebook_bits {bits} outside 0..{MAX_BITS}"
        if payload_len != bits:
            return "payload_length", f"payload has {payload_len} bytes, a {bits}-bit codebook needs {bits}"
        if step >= self.max_steps:
            return "step_out_of_range", f"step {step} beyond the {self.max_steps}-step cap"
        if self.episode is not None:
            if episode < self.episode:
                return "stale_episode", f"episode {episode} older than the current episode {self.episode}"
            if episode == self.episode and step <= self.last_message_step:
                return "out_of_order", (
                    f"step {step} of episode {episode} not after the last handled step {self.last_message_step}"
                )
        return None

    def _begin(self, episode: int, step: int, revising: bool = False) -> None:
        """New episode (reset memory) and/or bridge a step gap with no-transmission steps
        (``revising``: steps it had acted on in silence, not counted as bridged)."""
        if episode != self.episode:
            self.runtime.reset()
            self.episode = episode
            self.last_step = self.last_message_step = -1
            self._after_message = None
            self.episodes_seen += 1
        while self.last_step + 1 < step:
            self._act(self.zero, 0)
            self.last_step += 1
            self.bridged_steps += not revising

    def _save(self) -> None:
        rt = self.runtime
        r = rt.receiver
        self._after_message = (rt.state, r.held, r.bits, r.aoi, r.last_action)

    def _restore(self) -> None:
        """Back to the memory after the last message (or the episode's start)."""
        rt = self.runtime
        if self._after_message is None:
            rt.reset()
        else:  # the tensors are never modified in place, so the saved ones are as they were
            r = rt.receiver
            rt.state, r.held, r.bits, r.aoi, r.last_action = self._after_message
        self.last_step = self.last_message_step

    def _act(self, zq: torch.Tensor, bits: int) -> tuple[int, float, float]:
        action, prob, value = self.runtime.act(zq, self.bits_t[bits])
        return int(action[0]), float(prob[0]), float(value[0])

    @torch.inference_mode()
    def receive(self, episode: int, step: int, bits: int, payload: bytes) -> RobotStep:
        """Act on one validated message (call :meth:`reason` first). A message for a step
        the robot already acted on in silence (real time) revises it: see :meth:`catch_up`."""
        if bits:
            idx = torch.from_numpy(wire.unpack(payload, bits))
            table = self.tables[bits]
            assert table is not None  # bits in 1..6 (reason() checked it)
            zq = table[idx].reshape(1, FEATURE_DIM)
        else:
            zq = self.zero
        revising = episode == self.episode and step <= self.last_step
        if revising:
            self._restore()
            self.revised_steps += 1
        self._begin(episode, step, revising)
        a, p, v = self._act(zq, bits)
        self.last_step = self.last_message_step = step
        self._save()
        return RobotStep(episode, step, a, p, v, bits)

    @torch.inference_mode()
    def catch_up(self, step: int) -> RobotStep | None:
        """After a revising :meth:`receive`, act in silence again up to ``step`` (the last
        step acted for before it); the action for ``step``, or None if nothing was replayed."""
        if self.episode is None or step <= self.last_step:
            return None
        r = None
        while self.last_step < step:
            r = self.silence(self.episode, self.last_step + 1)
        return r

    @torch.inference_mode()
    def silence(self, episode: int, step: int) -> RobotStep:
        """Act for ``(episode, step)`` with no message ("no transmission")."""
        self._begin(episode, step)
        a, p, v = self._act(self.zero, 0)
        self.last_step = step
        return RobotStep(episode, step, a, p, v, 0)


def load_robot_models(vqvae_path: str | os.PathLike[str] | None, robot_path: str | os.PathLike[str] | None,
                variant: str = "robust") -> tuple[VQVAE, Robot, dict[str, str]]:
    """Load the VQ-VAE (codebooks) and the robot; empty paths mean the shipped defaults."""
    from dfc_ros import checkpoint, models_registry

    vq_p = models_registry.require(Path(vqvae_path or models_registry.vqvae_path()), "VQ-VAE")
    rb_p = models_registry.require(Path(robot_path or models_registry.robot_path(variant)), f"robot ({variant})")
    vq = load_vqvae(vq_p)
    robot = Robot.load(rb_p)
    if robot.spec.variant not in models_registry.ROBOT_VARIANTS:
        raise checkpoint.CheckpointError(f"{rb_p} is a {robot.spec.variant!r} robot (it acts on decoded images); "
                                         f"the robot node runs {' / '.join(models_registry.ROBOT_VARIANTS)} ones")
    return vq.eval(), robot, {"vqvae": str(vq_p), "robot": str(rb_p)}


# -- sim ----------------------------------------------------------------------------------------


@dataclass
class Lane:
    """One CartPole and the episode it is running (``sim_node``: "Episodes in flight")."""

    env: Any  # gymnasium CartPoleEnv (unwrapped)
    next_episode: int  # the id it runs next (lane j: j, j + K, ...)
    episode: int = -1
    step_idx: int = 0
    ep_return: float = 0.0
    pending_action: int | None = None  # the action applied (lockstep) / to apply (realtime) this step
    early_action: int | None = None  # realtime: an action for the next step, received before its state
    pending_bits: int = UNKNOWN_BITS  # the codebook_bits those two Actions reported
    early_bits: int = UNKNOWN_BITS
    pending_stamp: int | None = None  # realtime: robot stamps (ns) of pending_action / early_action
    early_stamp: int | None = None
    publish_t: float = 0.0  # perf_counter when its current state was published
    last_action: int = 0  # realtime fallback: the episode's last applied action (0 before its first)


# publish(lane, applied action, its codebook bits, reward, terminated, truncated, deadline missed, interrupted)
PublishState = Callable[["Lane", int, int, float, bool, bool, bool, bool], None]


class SimCore:
    """The sim's episodes without ROS (``sim_node``'s module doc has the rules): lanes of CartPole,
    the episodes they run, lockstep and real-time action handling, interruptions. It calls
    ``publish`` for every state and ``finished`` once the run's episodes are complete."""

    def __init__(self, episodes: int, seed: int, max_steps: int, parallel_episodes: int, realtime: bool,
                 publish: PublishState, finished: Callable[[], None]) -> None:
        from gymnasium.envs.classic_control.cartpole import CartPoleEnv

        self.episodes_wanted, self.seed, self.max_steps = episodes, seed, max_steps
        self.parallel_episodes, self.realtime = parallel_episodes, realtime
        self._publish, self._finished = publish, finished
        self.lanes = [Lane(CartPoleEnv(), j) for j in range(parallel_episodes)]
        self._lane_of: dict[int, Lane] = {}  # episode id -> its lane while it runs (a retired lane has none)
        self.interrupted: list[dict[str, int]] = []  # {"episode", "step"} of each interrupted one
        self.lengths_by_episode: dict[int, int] = {}
        self.returns_by_episode: dict[int, float] = {}
        self.total_steps = 0
        self.deadline_misses = 0
        self.late_actions = 0
        self.revised_actions = 0  # realtime: a later action for the same step replaced the first
        self.early_actions = 0  # realtime: an action for the next step before its state
        self.ignored_actions = 0
        self.faults_by_episode: dict[int, dict[str, int]] = {}  # realtime: misses and late actions per episode
        self.latencies_s = SampleWindow()
        self.started = False
        self.done = False

    @property
    def lengths(self) -> list[int]:
        """Completed episodes' lengths, by episode id."""
        return [self.lengths_by_episode[e] for e in sorted(self.lengths_by_episode)]

    @property
    def returns(self) -> list[float]:
        return [self.returns_by_episode[e] for e in sorted(self.returns_by_episode)]

    def start(self) -> None:
        """Every lane's first episode (its state 0)."""
        self.started = True
        for lane in self.lanes:
            self._begin_episode(lane)

    def interrupt_unanswered(self, now: float, timeout_s: float) -> list[tuple[int, int]]:
        """Lockstep: end every episode whose current state has waited ``timeout_s`` for its action
        as interrupted (a marker state), start the next; returns their (episode, step)."""
        out = []
        for lane in self.lanes:
            if self.done or lane.episode not in self._lane_of or now - lane.publish_t < timeout_s:
                continue
            out.append((lane.episode, lane.step_idx))
            self.interrupted.append({"episode": lane.episode, "step": lane.step_idx})
            self._publish(lane, -1, UNKNOWN_BITS, 0.0, False, False, False, True)
            self._next_episode(lane)
        return out

    def _begin_episode(self, lane: Lane) -> None:
        """Reset ``lane`` for its next episode and publish its state 0, or retire the lane
        if the run needs no episode of that id: the run uses ids below ``episodes`` plus
        one more per interrupted episode (so that ``episodes`` complete, as with K = 1)."""
        self._lane_of.pop(lane.episode, None)
        episode = lane.next_episode
        if self.episodes_wanted and episode >= self.episodes_wanted + len(self.interrupted):
            return
        lane.episode, lane.next_episode = episode, episode + self.parallel_episodes
        lane.step_idx, lane.ep_return, lane.pending_action, lane.last_action = 0, 0.0, None, 0
        lane.early_action = lane.pending_stamp = lane.early_stamp = None
        lane.pending_bits = lane.early_bits = UNKNOWN_BITS
        lane.env.reset(seed=self.seed + episode)
        self._lane_of[episode] = lane
        self._publish(lane, -1, UNKNOWN_BITS, 0.0, False, False, False, False)

    def _next_episode(self, lane: Lane) -> None:
        """The lane's episode is over: its next one (an interruption may also give a retired
        lane one more), or finish when every lane is done."""
        self._begin_episode(lane)
        for other in self.lanes:
            if other.episode not in self._lane_of:
                self._begin_episode(other)
        if not self._lane_of:
            self.done = True
            self._finished()

    def _advance(self, lane: Lane, action: int, bits: int, missed: bool = False) -> None:
        """Apply ``action`` (computed from a ``bits`` message) to the lane's current step, publish
        the new state; next episode if done."""
        lane.env.step(int(action))
        lane.step_idx += 1
        self.total_steps += 1
        lane.last_action = int(action)
        state = np.asarray(lane.env.state, dtype=np.float64)
        terminated = bool(cartpole.terminated(state[None])[0])
        truncated = not terminated and lane.step_idx >= self.max_steps
        reward = 0.0 if terminated else float(cartpole.control_reward(state[None])[0])
        lane.ep_return += reward
        self._publish(lane, action, bits, reward, terminated, truncated, missed, False)
        if not (terminated or truncated):
            lane.pending_action, lane.early_action = lane.early_action, None
            lane.pending_stamp, lane.early_stamp = lane.early_stamp, None
            lane.pending_bits, lane.early_bits = lane.early_bits, UNKNOWN_BITS
            return
        self.lengths_by_episode[lane.episode] = lane.step_idx
        self.returns_by_episode[lane.episode] = lane.ep_return
        self._next_episode(lane)

    def action(self, episode: int, step: int, action: int, t_recv: float, stamp_ns: int | None = None,
               bits: int = UNKNOWN_BITS) -> None:
        """An Action message (``stamp_ns``: its header stamp, the robot's clock; ``bits``: its
        codebook_bits). Lockstep: the current step's (first) one steps its lane at once; real
        time: see :meth:`_realtime_action`."""
        if self.done or not self.started:
            self.ignored_actions += 1
            return
        if self.realtime:
            self._realtime_action(episode, step, action, t_recv, stamp_ns, bits)
            return
        lane = self._lane_of.get(episode)
        if lane is None or step != lane.step_idx or lane.pending_action is not None:
            self.ignored_actions += 1  # another step's, or a duplicate for this one
            return
        self.latencies_s.append(t_recv - lane.publish_t)
        lane.pending_action = action
        self._advance(lane, action, bits)

    def _realtime_action(self, episode: int, step: int, action: int, t_recv: float,
                         stamp_ns: int | None = None, bits: int = UNKNOWN_BITS) -> None:
        """The last action for the current step before the tick wins (see the module doc):
        the last by the robot's stamp when there is one (the robot stamps its actions in
        increasing order), so a copy of an older action that arrives later -- a replay of a
        provisional action after its revision -- changes nothing (ignored)."""
        lane = self.lanes[0]  # real time runs one lane
        key, current = (episode, step), (lane.episode, lane.step_idx)
        if key < current:
            self.late_actions += 1
            self._fault(episode, "late_actions")
        elif key == current:
            if lane.pending_action is None:
                self.latencies_s.append(t_recv - lane.publish_t)
            elif stamp_ns is not None and lane.pending_stamp is not None and stamp_ns <= lane.pending_stamp:
                self.ignored_actions += 1
                return
            else:
                self.revised_actions += 1
            lane.pending_action, lane.pending_stamp, lane.pending_bits = action, stamp_ns, bits
        elif key == (lane.episode, lane.step_idx + 1):
            if stamp_ns is not None and lane.early_stamp is not None and stamp_ns <= lane.early_stamp:
                self.ignored_actions += 1
                return
            lane.early_action, lane.early_stamp, lane.early_bits = action, stamp_ns, bits
            self.early_actions += 1
        else:
            self.ignored_actions += 1

    def _fault(self, episode: int, kind: str) -> None:
        """Count a real-time timing fault against its episode (the stats list them per episode)."""
        counts = self.faults_by_episode.setdefault(episode, {"deadline_misses": 0, "late_actions": 0})
        counts[kind] += 1

    def tick(self) -> None:
        """Real time: the clock's tick applies the step's action, or the fallback (a miss)."""
        lane = self.lanes[0]  # real time runs one lane
        if self.done:
            return
        if lane.pending_action is None:
            self.deadline_misses += 1
            self._fault(lane.episode, "deadline_misses")
            self._advance(lane, lane.last_action, UNKNOWN_BITS, missed=True)
        else:
            self._advance(lane, lane.pending_action, lane.pending_bits)

    def stats(self) -> dict[str, Any]:
        return {
            "parallel_episodes": self.parallel_episodes,
            "episodes": len(self.lengths),
            "lengths": self.lengths,
            "returns": self.returns,
            "mean_episode_length": float(np.mean(self.lengths)) if self.lengths else 0.0,
            "steps": self.total_steps,
            "deadline_misses": self.deadline_misses,
            "late_actions": self.late_actions,
            "revised_actions": self.revised_actions,
            "early_actions": self.early_actions,
            "ignored_actions": self.ignored_actions,
            "timing_faults_by_episode": {str(e): c for e, c in sorted(self.faults_by_episode.items())},
            "interrupted_episodes": len(self.interrupted),
            "interrupted": self.interrupted,
            "latency_ms": percentiles(1e3 * self.latencies_s.values()),
        }


# -- channel relay --------------------------------------------------------------------------


def check_channel(loss: float, delay_ms: float, jitter_ms: float) -> None:
    """Raise ``ValueError`` with a one-line reason for impossible channel settings."""
    if not 0.0 <= loss <= 1.0:
        raise ValueError(f"channel loss must be in [0, 1], got {loss:g}")
    if delay_ms < 0 or jitter_ms < 0:
        raise ValueError(f"channel delay and jitter must be >= 0 ms, got {delay_ms:g} / {jitter_ms:g}")


class ChannelCore:
    """The relay's decisions, without ROS: erase or not (``envs/erasure.py``: one draw per
    (episode, step), the pattern of the batched system with the same seed), and when to deliver."""

    def __init__(self, loss: float, delay_ms: float, jitter_ms: float, seed: int, lockstep: bool):
        check_channel(loss, delay_ms, jitter_ms)
        self.loss, self.delay_s, self.jitter_s = loss, delay_ms / 1e3, jitter_ms / 1e3
        self.lockstep = lockstep
        self.erasures = Erasures(loss, seed)
        self.rng = np.random.default_rng(seed)  # the delays' jitter
        self.erased = 0
        self.passed = 0

    def erase(self, episode: int, step: int, codebook_bits: int) -> bool:
        """Whether the message of (episode, step) with ``codebook_bits`` is erased (a "nothing
        sent" marker never is)."""
        if codebook_bits > 0 and bool(self.erasures.erased(episode, step)[0]):
            self.erased += 1
            return True
        self.passed += 1
        return False

    def delay(self) -> float:
        return self.delay_s + (self.rng.uniform(0.0, self.jitter_s) if self.jitter_s > 0 else 0.0)
