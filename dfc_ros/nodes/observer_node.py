"""dfc observer node: camera -> VQ-VAE encoder -> codebook choice -> bit-packed Features.

Subscribes ``/dfc/sim_state`` (the true state, for the camera) and, in real time, ``/dfc/action``
(the robot's actions fed back into the policy's memory); publishes ``/dfc/features``.

Per non-final SimState (episode e, step t), in ``cores.ObserverCore`` (a plain class the
benchmark uses too):
1. render the frame with ``sim.render.DEFAULT_CAMERA``; the observation is the previous and
   the current frame (step 0 duplicates its frame, and the policy's memory is reset);
2. encode (VQ-VAE encoder, batch 1, ``torch.inference_mode``, one thread);
3. feedback: before choosing for step t the policy is told the robot's action for step t-1
   and the codebook bits the robot reports it received for it (0 = the message was lost: the
   policy's copies of the robot side take that step again without it, ``agents/observer.py``).
   In lockstep that is the action and ``action_codebook_bits`` the SimState says were applied
   to reach step t: the robot's Action (e, t-1) by construction, so the node does not read
   ``/dfc/action`` (``action_topic`` auto; one delivery and one callback fewer a step). In real
   time it is the Action (e, t-1) from ``/dfc/action`` if it has already arrived (the Action
   and the next SimState come from different writers, so either may arrive first), otherwise
   the state's (a fallback state does not know the bits: the message is taken as delivered);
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

Checks before a message touches any state: with a run key (``key_file``, ``nodes/auth.py``)
every SimState and every Action must carry this run's tag (``undecodable``, ``no_tag``,
``bad_tag``), and Features go out tagged. Per lane, a non-final state must come after the last
one stepped on (``out_of_order`` / ``stale_episode``: a duplicate, or a replay of this run's own
states) unless it is a restarted sim's step 0 (a later stamp; without a key also a step 0 after
2 s without states); of several actions for one step the latest by the robot's stamp is the
feedback. Rejections are counted by topic and reason in the stats.

Episodes in flight (``parallel_episodes`` K > 1, lockstep; see ``sim_node``): one
``ObserverCore`` per lane (its own frames, feedback and policy memory; the encoder's weights
are shared), the state of episode e goes to lane ``e % K``.

Start-up gate (no fixed sleeps): the sim_state subscription is created only once the
features publisher has matched the nodes named in ``features_subscribers`` (robot, recorder;
a bystander subscriber does not count: ``runtime.PeerNeed``). The robot only subscribes to
features after its action publisher matched the sim, this node and the recorder, so when the
sim sees this node's subscription the whole chain is ready (see ``sim_node``).
"""

from __future__ import annotations

# Network safety first: sets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST before rclpy loads.
from dfc_ros.nodes.common import ShutdownRequest  # isort: skip

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from dfc_msgs.msg import Action, Features, SimState
from rclpy.serialization import deserialize_message, serialize_message
from rclpy.subscription import Subscription

from dfc_ros.bag.traffic import TrafficCounter
from dfc_ros.nodes.auth import Kind
from dfc_ros.nodes.cores import ObserverCore, load_observer_models
from dfc_ros.nodes.process import SampleWindow, percentiles, wire_size
from dfc_ros.nodes.qos import TOPIC_ACTION, TOPIC_FEATURES, TOPIC_SIM_STATE, qos_profile
from dfc_ros.nodes.runtime import (
    LINK_PARAMETERS,
    OBSERVER,
    PARALLEL_EPISODES_PARAMETER,
    RECORDER,
    ROBOT,
    DfcNode,
    PeerNeed,
    action_readers,
    peer_names,
    run_node_main,
    wait_acked,
)


class ObserverNode(DfcNode):
    """Thin ROS shell over :class:`ObserverCore` (see the module doc)."""

    NAME = OBSERVER
    PROG = "dfc-observer"
    SUMMARY = ("dfc observer: sim states -> camera frames -> VQ-VAE features -> codebook choice -> bit-packed\n"
               "Features on /dfc/features; the robot's actions on /dfc/action are its feedback.")
    PARAMETERS = {
        "mode": ("lockstep", "lockstep (skips are explicit 0-bit messages) | realtime (skips are silence)"),
        "level": ("C", "observer level A|B|C (picks the default model)"),
        "beta": (0.1, "observer cost per bit (picks the default model)"),
        "robot": ("robust", "robot variant the observer was trained with (picks the default model)"),
        "observer_path": ("", "observer checkpoint (default: models/observer_<level>_beta<beta>_<robot>)"),
        "vqvae_path": ("", "VQ-VAE checkpoint (default: the shipped one)"),
        "robot_path": ("", "robot checkpoint for an observer trained with a robot replica "
                           "(default: the shipped robot_<robot>)"),
        "static_bits": (-1, "0..6: send this codebook every step (static baseline, no policy); -1 = policy"),
        "greedy": (True, "greedy policy (deterministic); false = sample with the seed"),
        "seed": (0, "policy sampling seed (only when not greedy)"),
        "fast_encoder": (True, "batch-1 encoder that computes only where the frame differs from the background "
                               "(codec/fast_encoder.py: StepEncoder; same weights)"),
        "features_subscribers": (f"{ROBOT},{RECORDER}", "node names whose /dfc/features subscriptions to wait for"),
        "action_topic": ("auto", "read the robot's actions on /dfc/action as feedback: auto = in realtime mode only "
                                 "(in lockstep every SimState carries them) | on | off"),
        "parallel_episodes": PARALLEL_EPISODES_PARAMETER,
        **LINK_PARAMETERS,
    }

    def __init__(self, parameter_overrides: list[Any] | None = None, stop: ShutdownRequest | None = None) -> None:
        super().__init__(parameter_overrides, stop)
        p = self.params
        torch.set_num_threads(1)
        vq, policy, self.model_info = load_observer_models(
            str(p["level"]), float(p["beta"]), str(p["robot"]), p["vqvae_path"], p["observer_path"],
            int(p["static_bits"]), bool(p["greedy"]), int(p["seed"]), p["robot_path"])
        first = ObserverCore(vq, policy, fast_encoder=bool(p["fast_encoder"]))
        self.cores = [first] + [ObserverCore(vq, policy.spawn(int(p["seed"]) + j), encoder=first.encoder,
                                             fast_encoder=bool(p["fast_encoder"]))
                                for j in range(1, self.parallel_episodes)]
        for core in self.cores:
            core.warm_up()
        self.restart_gap_s = None if self.auth.enabled else 2.0  # see admit_state / the module doc
        self.traffic = TrafficCounter()
        self.received = TrafficCounter()
        self.core_s = SampleWindow()  # render + encode + policy + quantize + pack
        self.callback_s = SampleWindow()  # the whole callback (deserialize .. publish)
        self.decisions = 0
        self.sum_bits = 0
        self.final_states = 0
        self._msg = Features()
        self._qos = qos_profile()
        self.features_pub = self.create_publisher(Features, TOPIC_FEATURES, self._qos)
        action_topic = str(p["action_topic"])
        if action_topic not in ("auto", "on", "off"):
            raise ValueError(f"action_topic must be auto, on or off, got {action_topic!r}")
        self.action_sub: Subscription | None = None
        if action_topic == "on" or (action_topic == "auto" and OBSERVER in action_readers(self.mode)):
            self.action_sub = self.create_subscription(Action, TOPIC_ACTION, self._on_action, self._qos, raw=True)
        self.state_sub: Subscription | None = None
        peers = peer_names(p["features_subscribers"])
        self.get_logger().info(f"{self.mode} mode, observer {self.model_info['observer']}; waiting for "
                               f"{', '.join(peers)} on {TOPIC_FEATURES}")
        self.wait_for_peers([PeerNeed(self.features_pub, peers)], "features subscribers", self._listen)

    def _listen(self) -> None:
        self.state_sub = self.create_subscription(SimState, TOPIC_SIM_STATE, self._on_state, self._qos, raw=True)

    def _decode(self, topic: str, kind: Kind, cls: type, data: bytes, what: str) -> Any:
        """The message in ``data``, or None if it was rejected (no tag of this run, undecodable)."""
        why = self.auth.check(kind, data)
        if why is not None:
            self.reject(topic, *why, what=what)
            return None
        try:
            return deserialize_message(data, cls)
        except Exception as e:  # noqa: BLE001 - any undecodable CDR is a rejected message
            self.reject(topic, "undecodable", f"{type(e).__name__}: {e}", what=what)
            return None

    def _on_action(self, data: bytes) -> None:
        self.received.add(TOPIC_ACTION, wire_size(data))
        m = self._decode(TOPIC_ACTION, Kind.ACTION, Action, data, "Action")
        if m is None:
            return
        stamp_ns = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
        self.cores[m.episode % self.parallel_episodes].robot_acted(int(m.episode), int(m.step), int(m.action),
                                                                   stamp_ns, int(m.codebook_bits))

    def _on_state(self, data: bytes) -> None:
        t0 = time.perf_counter()
        self.received.add(TOPIC_SIM_STATE, wire_size(data))
        s = self._decode(TOPIC_SIM_STATE, Kind.SIM_STATE, SimState, data, "SimState")
        if s is None:
            return
        if s.terminated or s.truncated or s.interrupted:
            self.final_states += 1
            return
        core = self.cores[s.episode % self.parallel_episodes]
        stamp_ns = s.header.stamp.sec * 1_000_000_000 + s.header.stamp.nanosec
        why = core.admit_state(int(s.episode), int(s.step), stamp_ns, time.monotonic(), self.restart_gap_s)
        if why is not None:
            kind, text = why
            self.reject(TOPIC_SIM_STATE, kind, text, what="SimState")
            return
        t1 = time.perf_counter()
        bits, payload = core.step(int(s.episode), int(s.step), s.x, s.theta, int(s.action), int(s.action_codebook_bits))
        self.core_s.append(time.perf_counter() - t1)
        self.decisions += 1
        self.sum_bits += bits
        if bits or self.mode == "lockstep" or s.step == 0:
            m = self._msg
            m.header.stamp = s.header.stamp
            m.episode, m.step, m.codebook_bits = s.episode, s.step, bits
            m.payload = payload
            out = self.auth.sign(Kind.FEATURES, serialize_message(m))
            self.features_pub.publish(out)
            self.traffic.add_features(TOPIC_FEATURES, wire_size(out), bits)
        self.callback_s.append(time.perf_counter() - t0)

    def finalize(self) -> bool | None:
        """Wait until the last messages reached every subscriber (see ``ack_timeout_s``)."""
        return wait_acked(self.features_pub, self.ack_timeout_s)

    def stats(self) -> dict[str, Any]:
        return {
            **super().stats(),
            "models": self.model_info,
            "decisions": self.decisions,
            "sum_codebook_bits": self.sum_bits,
            "avg_bits_per_feature": self.sum_bits / self.decisions if self.decisions else 0.0,
            "parallel_episodes": self.parallel_episodes,
            "bits_histogram": np.sum([c.bits_hist for c in self.cores], axis=0).tolist(),
            "final_states": self.final_states,
            "feedback_from_action_topic": sum(c.feedback_from_topic for c in self.cores),
            "feedback_from_sim_state": sum(c.feedback_from_state for c in self.cores),
            "feedback_bits_unknown": sum(c.feedback_unknown for c in self.cores),
            "messages_reported_lost": sum(c.lost_messages for c in self.cores),
            "sim_restarts": max(c.restarts for c in self.cores),
            **self.rejection_stats(),
            "compute_ms": percentiles(1e3 * self.core_s.values()),
            "callback_ms": percentiles(1e3 * self.callback_s.values()),
            "sent": self.traffic.as_dict(),
            "received": self.received.as_dict(),
        }


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``dfc-observer``."""
    return run_node_main(ObserverNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())
