"""Level C with a model-based receiver: how few bits keep the pole up when the robot side knows
CartPole's dynamics (a feasibility measurement for the Level C bar, not a shipped scheme).

Sender: a fixed schedule, a message of ``v`` bits per feature every ``k`` steps from each
episode's first step (no policy), or an event rule: a message whenever the LQR force computed
from the robot's filter differs by more than ``--trigger`` newtons from the one computed from the
sender's own filter (which decodes every frame at 6 bits; the sender can hold an exact copy of
the robot's filter, as it knows what was delivered).
Receiver (the robot side): an extended Kalman filter over the state ``(x, x_dot, theta,
theta_dot)``: on every step it predicts through the exact CartPole step with the action it
applied (``sim/cartpole.step_batch``; its Jacobian by central differences), and on a message it
updates with the VQ-VAE scene decoder's cart position and pole angle of the current frame
(``SceneDecoder.params``), whose error covariance per codebook is measured first on other
episodes (random pushes). Controller: the sign of an LQR force on the filtered state (discrete
Riccati on CartPole's linearization at upright). Baselines in the same run: the same controller
on the true state (the controller's own limit), and, on the fixed schedules, on the general
Level B estimator's output (an LSTM over the messages and actions, no physics).

    .venv/bin/python bench/model_receiver.py [--episodes 100] [--seeds 10000,20000] \
        [--schedules 3x12,6x25,3xe,4xe] [--trigger 15] [--json results/model_receiver.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from dfc_ros import models_registry
from dfc_ros.agents.estimator import Estimator, EstimatorRuntime
from dfc_ros.agents.robot import Receiver
from dfc_ros.codec.scene import SceneDecoder
from dfc_ros.codec.vqvae import MAX_BITS, VQVAE, load_vqvae
from dfc_ros.envs.remote_pomdp import CameraCartPole, FeatureLink
from dfc_ros.sim import cartpole as cp

H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])  # the decoder measures x and theta
P0 = np.diag([0.1, 0.5, 0.01, 0.5])  # prior covariance at an episode's start (reset states are within +-0.05)
Q = np.diag([1e-8, 1e-6, 1e-8, 1e-6])  # process noise: the sim is deterministic; a floor for the linearization
# The filter's state is kept in a box around what a running episode can reach (|x| <= 2.4 m, |theta| <= 12 deg
# before it ends): an estimate far outside it only comes from a diverging linearization.
BOX = np.array([3.0, 5.0, 0.5, 5.0])


def lqr_gain() -> np.ndarray:
    """The LQR gain of CartPole's Euler step (``cartpole.step_batch``) linearized at upright,
    the force as input: the step is affine in the force, so the Jacobian at zero force is the
    mean of those at the two pushes and the input column their difference over 2 x the push."""
    s0, left, right = np.zeros((1, 4)), np.array([0]), np.array([1])
    a = (jacobians(s0, left)[0] + jacobians(s0, right)[0]) / 2
    b = ((cp.step_batch(s0, right) - cp.step_batch(s0, left))[0] / (2 * cp.FORCE_MAG)).reshape(4, 1)
    q, r = np.diag([1.0, 1.0, 100.0, 10.0]), np.array([[0.01]])
    p = q.copy()
    for _ in range(5000):
        k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        p = q + a.T @ p @ (a - b @ k)
    return k[0]


def jacobians(s: np.ndarray, action: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """``d step_batch / d state`` at each row of ``s`` ``(N, 4)`` -> ``(N, 4, 4)``."""
    n = len(s)
    plus = (s[:, None, :] + eps * np.eye(4)[None]).reshape(-1, 4)
    minus = (s[:, None, :] - eps * np.eye(4)[None]).reshape(-1, 4)
    a = np.repeat(action, 4)
    d = (cp.step_batch(plus, a) - cp.step_batch(minus, a)).reshape(n, 4, 4) / (2 * eps)
    return d.transpose(0, 2, 1)  # rows: outputs, columns: the perturbed input


class Filter:
    """The EKF of ``n`` episodes (see the module doc); ``noise``: the measurement covariance per codebook."""

    def __init__(self, n: int, noise: dict[int, np.ndarray]):
        self.noise = noise
        self.s, self.p = np.zeros((n, 4)), np.tile(P0, (n, 1, 1))

    def update(self, zpos: np.ndarray, bits: np.ndarray) -> None:
        """The decoded (x, theta) ``zpos (N, 2)`` of the episodes where ``bits > 0``."""
        got = np.nonzero(bits > 0)[0]
        if not len(got):
            return
        r = np.stack([self.noise[int(b)] for b in bits[got]])
        hp = H @ self.p[got]  # (k, 2, 4)
        gain = np.linalg.solve(hp @ H.T + r, hp).transpose(0, 2, 1)  # (k, 4, 2)
        self.s[got] = np.clip(self.s[got] + np.einsum("kij,kj->ki", gain, zpos[got] - self.s[got] @ H.T), -BOX, BOX)
        self.p[got] = self.p[got] - gain @ hp

    def predict(self, action: np.ndarray) -> None:
        jac = jacobians(self.s, action)
        self.p = jac @ self.p @ jac.transpose(0, 2, 1) + Q
        self.s = np.clip(cp.step_batch(self.s, action), -BOX, BOX)

    def reset(self, done: np.ndarray) -> None:
        self.s[done], self.p[done] = 0.0, P0


def decoded_positions(vq: VQVAE, link: FeatureLink, env: CameraCartPole, bits: np.ndarray) -> np.ndarray:
    """The scene decoder's (x, theta) of the current frame from each episode's ``bits`` message."""
    z = link.encode_frames(env.prev_frame, env.frame)
    _, zq = link.quantize(z, torch.as_tensor(np.maximum(bits, 1)))
    decoder = vq.decoder
    assert isinstance(decoder, SceneDecoder), "the measurement is the scene decoder's"
    with torch.no_grad():
        return decoder.params(zq.reshape(len(bits), 8, -1)).numpy().astype(np.float64)[:, 1, :2]


def measurement_noise(vq: VQVAE, n: int = 400, steps: int = 15, seed: int = 777) -> dict[int, np.ndarray]:
    """Per codebook, the covariance of the decoded (x, theta) error on random-push episodes."""
    env = CameraCartPole(n, seed)
    link = FeatureLink(vq, env.camera)
    rng = np.random.default_rng(seed)
    errs: dict[int, list[np.ndarray]] = {b: [] for b in range(1, MAX_BITS + 1)}
    for _ in range(steps):
        for b in errs:
            errs[b].append(decoded_positions(vq, link, env, np.full(n, b)) - env.state[:, [0, 2]])
        env.step(rng.integers(0, 2, n))
    return {b: np.cov(np.concatenate(e).T) for b, e in errs.items()}


def run(vq: VQVAE, estimator: Estimator, gain: np.ndarray, noise: dict[int, np.ndarray], n: int, seed: int,
        bits_per: int, every: int, receiver: str, trigger: float = 15.0) -> dict:
    """``n`` episodes (one per slot), the controller acting on ``receiver``'s state: "ekf",
    "estimator" or "truth" (nothing sent). The sender: a ``bits_per``-bit message every ``every``
    steps, or with ``every`` 0 whenever the robot's filter's LQR force is more than ``trigger``
    N from the sender's own filter's (an EKF on a 6-bit decode of every frame; it holds an exact
    copy of the robot's filter, which only depends on what was delivered) and on each episode's
    first step."""
    env = CameraCartPole(n, seed)
    link = FeatureLink(vq, env.camera)
    held, est = Receiver(n), EstimatorRuntime(estimator, n)
    robot, own = Filter(n, noise), Filter(n, noise)
    active, length, t = np.ones(n, bool), np.zeros(n, np.int64), np.zeros(n, np.int64)
    bits_sent, sq_err, steps = 0.0, 0.0, 0

    def push(state: np.ndarray) -> np.ndarray:
        return ((-(state @ gain)) > 0).astype(np.int64)

    while active.any():
        if receiver == "truth":
            bits = np.zeros(n, np.int64)
        elif every > 0:
            bits = np.where(t % every == 0, bits_per, 0)
        else:
            own.update(decoded_positions(vq, link, env, np.full(n, MAX_BITS)), np.full(n, MAX_BITS))
            bits = np.where((t == 0) | (np.abs((robot.s - own.s) @ gain) > trigger), bits_per, 0)
        if receiver == "ekf":
            robot.update(decoded_positions(vq, link, env, bits), bits)
            use = robot.s
        elif receiver == "estimator":
            z = link.encode_frames(env.prev_frame, env.frame)
            bt = torch.as_tensor(bits)
            held.receive(link.quantize(z, bt)[1], bt)
            use = est.estimate(held).numpy().astype(np.float64)
        else:
            use = env.state.copy()
        action = push(use)
        sq_err += float(((use - env.state) ** 2).mean(1)[active].sum())
        bits_sent += float(bits[active].sum())
        steps += int(active.sum())
        robot.predict(action)
        if every == 0:
            own.predict(action)
        held.acted(action)
        _, term, trunc = env.step(action)
        done = term | trunc
        est.acted(action, done)
        length[active] += 1
        t += 1
        if done.any():
            t[done] = 0
            robot.reset(done)
            own.reset(done)
            held.reset(torch.as_tensor(done))
            est.reset(torch.as_tensor(done))
        active &= ~done
    return {"mean_episode_length": float(length.mean()), "sem_episode_length": float(length.std(ddof=1) / np.sqrt(n)),
            "min_episode_length": int(length.min()), "avg_bits_per_feature": bits_sent / steps,
            "state_mse": sq_err / steps}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=100, help="test episodes per seed")
    ap.add_argument("--seeds", default="10000,20000", help="episode seeds (the test stream and a second one)")
    ap.add_argument("--schedules", default="3x12,6x25,3xe,4xe",
                    help="VxK: a V-bit message every K steps (V/K bits per feature); Vxe: a V-bit message when "
                         "the robot's filter's LQR force is more than --trigger N from the sender's")
    ap.add_argument("--trigger", type=float, default=15.0, help="the event rule's force difference (N)")
    ap.add_argument("--baselines", action=argparse.BooleanOptionalAction, default=True,
                    help="also the controller on the true state and on the Level B estimator")
    ap.add_argument("--json", type=Path, default=None, help="write the rows here")
    args = ap.parse_args()
    try:
        seeds = [int(x) for x in args.seeds.split(",")]
        schedules = [tuple(int(v) if v != "e" else 0 for v in s.split("x")) for s in args.schedules.split(",")]
    except ValueError:
        ap.error("--seeds: integers; --schedules: VxK items such as 2x8")
    if args.episodes < 2 or any(len(s) != 2 or not 1 <= s[0] <= MAX_BITS or s[1] < 0 for s in schedules):
        ap.error(f"--episodes >= 2; each schedule VxK (K >= 1) or Vxe with 1 <= V <= {MAX_BITS}")
    torch.set_num_threads(2)
    vq = load_vqvae(models_registry.vqvae_path())
    estimator = Estimator.load(models_registry.estimator_path())
    gain = lqr_gain()
    t0 = time.perf_counter()
    noise = measurement_noise(vq)
    rows = []
    for seed in seeds:
        cases = [(v, k, "ekf") for v, k in schedules]
        if args.baselines:
            cases = [(0, 1, "truth")] + cases + [(v, k, "estimator") for v, k in schedules if k > 0]
        for v, k, receiver in cases:
            r = run(vq, estimator, gain, noise, args.episodes, seed, v, k, receiver, args.trigger)
            rows.append({"seed": seed, "bits": v, "every": k or None, "trigger": None if k else args.trigger,
                         "receiver": receiver, **r})
            when = f"every {k:2d}" if k else "on event"
            print(f"seed {seed} {receiver:9s} {v}-bit {when}: {r['mean_episode_length']:6.1f} steps "
                  f"(min {r['min_episode_length']}) at {r['avg_bits_per_feature']:.3f} bits/feature, "
                  f"state MSE {r['state_mse']:.2e}", flush=True)
    if args.json:
        args.json.write_text(json.dumps({
            "what": "Level C, fixed schedules, a model-based receiver (EKF on the scene decoder's x/theta, CartPole "
                    "dynamics) and an LQR-sign controller; baselines: the true state, the Level B estimator",
            "command": f"bench/model_receiver.py --episodes {args.episodes} --seeds {args.seeds} "
                       f"--schedules {args.schedules} --trigger {args.trigger:g}"
                       + ("" if args.baselines else " --no-baselines"),
            "lqr_gain": gain.tolist(), "measurement_std": {b: np.sqrt(np.diag(c)).tolist() for b, c in noise.items()},
            "seconds": time.perf_counter() - t0, "rows": rows}, indent=2) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
