"""Steps per second of the Gymnasium environment ``dfc_ros/RemoteCartPole-v0`` (``envs/gym_env.py``):
the single environment as ``gymnasium.make`` makes it (its wrappers included) and the vector
environment of ``gymnasium.make_vec`` over the batched system, each sub-environment step
counted as one step; and, for what the environment adds, ``RemoteSystem``'s own ``observe`` +
``transmit`` loop at the same batch sizes (``system_1``, ``system_<n>``). The four run in
alternating blocks (``--rounds`` of ``--steps`` / rounds steps each), so a change in the
machine's load hits all alike. Uniformly random actions from seeded generators (episodes end by
falls and at 500 steps, so resets are in the timing); loading the models and the first reset
are not. One torch thread.

    .venv/bin/python bench/gym_env.py [--steps 4000] [--rounds 8] [--num-envs 16] [--level C] \
        [--replica] [--json results/gym_env_speed.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import dfc_ros.envs  # noqa: F401  (registers dfc_ros/RemoteCartPole-v0)
from dfc_ros.envs.gym_env import Models, RemoteCartPoleConfig
from dfc_ros.envs.system import RemoteSystem


def single_block(options: dict) -> Callable[[int], int]:
    env = gym.make("dfc_ros/RemoteCartPole-v0", **options)
    rng = np.random.default_rng(0)
    env.reset(seed=0)

    def run(steps: int) -> int:
        for _ in range(steps):
            _, _, terminated, truncated, _ = env.step(int(rng.integers(7)))
            if terminated or truncated:
                env.reset()
        return steps
    return run


def vector_block(n: int, options: dict) -> Callable[[int], int]:
    envs = gym.make_vec("dfc_ros/RemoteCartPole-v0", num_envs=n, **options)
    rng = np.random.default_rng(0)
    envs.reset(seed=0)

    def run(steps: int) -> int:
        calls = max(1, steps // n)
        for _ in range(calls):
            envs.step(rng.integers(7, size=n))
        return calls * n
    return run


def system_block(n: int, options: dict) -> Callable[[int], int]:
    models = Models.load(RemoteCartPoleConfig(**options))
    system = RemoteSystem(n, 0, models.vqvae, models.robot)
    rng = np.random.default_rng(0)

    def run(steps: int) -> int:
        calls = max(1, steps // n)
        for _ in range(calls):
            system.observe()
            system.transmit(rng.integers(7, size=n))
        return calls * n
    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=4000, help="environment steps per measurement, all rounds together")
    ap.add_argument("--rounds", type=int, default=8, help="alternating blocks per measurement")
    ap.add_argument("--num-envs", type=int, default=16, help="sub-environments of the vector environment")
    ap.add_argument("--level", default="C", help="the environment's level (A, B, C)")
    ap.add_argument("--replica", action="store_true", help="with the robot replica's side inputs")
    ap.add_argument("--json", default="", help="write the results here")
    args = ap.parse_args()
    torch.set_num_threads(1)
    options = {"level": args.level, "beta": 0.1, "replica": args.replica}
    n = args.num_envs
    runs = {"single": single_block(options), "system_1": system_block(1, options),
            "vector": vector_block(n, options), f"system_{n}": system_block(n, options)}
    steps = dict.fromkeys(runs, 0)
    seconds = dict.fromkeys(runs, 0.0)
    block = max(1, args.steps // args.rounds)
    for _ in range(args.rounds):
        for name, run in runs.items():
            t0 = time.perf_counter()
            steps[name] += run(block)
            seconds[name] += time.perf_counter() - t0
    out = {"options": options, "num_envs": n, "rounds": args.rounds,
           **{name: {"steps": steps[name], "seconds": round(seconds[name], 3),
                     "steps_per_s": round(steps[name] / seconds[name], 1)} for name in runs},
           "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                       "load_average_1min_after": os.getloadavg()[0], "torch_threads": torch.get_num_threads()}}
    print(json.dumps(out, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
