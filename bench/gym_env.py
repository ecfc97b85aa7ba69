"""Steps per second of the Gymnasium environment ``dfc_ros/RemoteCartPole-v0`` (``envs/gym_env.py``):
the single environment as ``gymnasium.make`` makes it (its wrappers included) and the vector
environment of ``gymnasium.make_vec`` over the batched system, each sub-environment step
counted as one step; and, for what the environment adds, ``RemoteSystem``'s own
``observe`` + ``transmit`` loop at the same batch sizes (``system``). Uniformly random actions
from a seeded generator (episodes end by falls and at 500 steps, so resets are in the timing);
the models' loading and the first reset are not. One torch thread.

    .venv/bin/python bench/gym_env.py [--steps 3000] [--num-envs 16] [--level C] [--replica] \
        [--json results/gym_env_speed.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import dfc_ros.envs  # noqa: F401  (registers dfc_ros/RemoteCartPole-v0)


def single(steps: int, options: dict) -> dict:
    env = gym.make("dfc_ros/RemoteCartPole-v0", **options)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    episodes = 0
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(int(rng.integers(7)))
        if terminated or truncated:
            episodes += 1
            env.reset()
    dt = time.perf_counter() - t0
    return {"steps": steps, "seconds": dt, "steps_per_s": steps / dt, "episodes_ended": episodes}


def vector(steps: int, n: int, options: dict) -> dict:
    envs = gym.make_vec("dfc_ros/RemoteCartPole-v0", num_envs=n, **options)
    rng = np.random.default_rng(0)
    envs.reset(seed=0)
    calls = max(1, steps // n)
    episodes = 0
    t0 = time.perf_counter()
    for _ in range(calls):
        _, _, terminated, truncated, _ = envs.step(rng.integers(7, size=n))
        episodes += int((terminated | truncated).sum())
    dt = time.perf_counter() - t0
    return {"num_envs": n, "calls": calls, "steps": calls * n, "seconds": dt, "steps_per_s": calls * n / dt,
            "calls_per_s": calls / dt, "episodes_ended": episodes}


def system(steps: int, n: int, options: dict) -> dict:
    from dfc_ros.envs.gym_env import Models, RemoteCartPoleConfig
    from dfc_ros.envs.system import RemoteSystem

    models = Models.load(RemoteCartPoleConfig(**options))
    sys_ = RemoteSystem(n, 0, models.vqvae, models.robot)
    rng = np.random.default_rng(0)
    calls = max(1, steps // n)
    t0 = time.perf_counter()
    for _ in range(calls):
        sys_.observe()
        sys_.transmit(rng.integers(7, size=n))
    dt = time.perf_counter() - t0
    return {"num_envs": n, "steps": calls * n, "seconds": dt, "steps_per_s": calls * n / dt}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=3000, help="environment steps per measurement")
    ap.add_argument("--num-envs", type=int, default=16, help="sub-environments of the vector environment")
    ap.add_argument("--level", default="C", help="the environment's level (A, B, C)")
    ap.add_argument("--replica", action="store_true", help="with the robot replica's side inputs")
    ap.add_argument("--json", default="", help="write the results here")
    args = ap.parse_args()
    torch.set_num_threads(1)
    options = {"level": args.level, "beta": 0.1, "replica": args.replica}
    out = {"options": options, "single": single(args.steps, options),
           "vector": vector(args.steps, args.num_envs, options),
           "system_1": system(args.steps, 1, options),
           f"system_{args.num_envs}": system(args.steps, args.num_envs, options),
           "machine": {"cpu": platform.processor() or platform.machine(), "torch_threads": torch.get_num_threads()}}
    print(json.dumps(out, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
