"""Lockstep throughput: the multi-process system over DDS vs the same models in one process.

Rows:
- ``processes``: sim, observer and robot as three OS processes over DDS on loopback
  (``launch.run_system``, lockstep, no recorder unless ``--with-recorder``; then a second row
  with the recorder as a fourth process), one row per rclpy executor of ``--executors``
  (``nodes/common.py: make_executor``: the Python SingleThreadedExecutor, the C++ EventsExecutor)
  and per number of episodes in flight of ``--parallel`` (``dfc run --parallel K``: the sim
  runs K episodes at once, so the three processes work at the same time; the same episodes);
- ``dfc run defaults (+ recorder)``: ``run_system`` with ``RunConfig``'s defaults (its executor and
  episodes in flight) and the recorder, as ``dfc run --episodes N`` runs;
- ``in-process``: one loop calling the very same per-step code the nodes call
  (Gymnasium CartPole + ``ObserverCore.step`` + ``RobotCore.receive``), no DDS;
- ``RemoteSystem n=1``: the batched training/evaluation pipeline at batch 1, for reference.

Per row, the CPU time the processes spend per step (all of them together, start-up excluded:
a 1-episode run's CPU is subtracted), and the steps/s that would be if that CPU kept every
core busy. With one episode in flight the chain sim -> observer -> robot -> sim is serial and
part of that CPU is spent waiting (DDS threads and executors waking up), so it is an upper
bound of the 1-lane setup's CPU need, not of what overlapping episodes reaches.

Also the median per-step compute of the observer (render + encode + policy + pack) and of
the robot (unpack + lookup + act), measured in the in-process loop and inside the nodes.
Both paths are deterministic (greedy policies, seeds ``seed + episode``), so the episode
lengths of the process run and the in-process loop must agree.

    .venv/bin/python bench/throughput.py --episodes 20 [--executors single,events] [--parallel 1,2,3]
        (a row "dfc run defaults (+ recorder)": ``dfc run`` as a user starts it, recording a bag)
        [--repeat 3] [--json out.json]
    .venv/bin/python bench/throughput.py --vqvae-path P --robot-path P --observer-path P
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

import numpy as np  # noqa: E402
import torch  # noqa: E402


def in_process(episodes: int, seed: int, vq_p: Path, rb_p: Path, ob_p: Path | None,
               level: str, beta: float, robot: str, static_bits: int) -> dict[str, Any]:
    """The nodes' per-step code in one loop (no ROS)."""
    from gymnasium.envs.classic_control.cartpole import CartPoleEnv

    from dfc_ros.nodes.cores import ObserverCore, RobotCore
    from dfc_ros.nodes.cores import load_observer_models as load_observer
    from dfc_ros.nodes.cores import load_robot_models as load_robot
    from dfc_ros.sim import cartpole

    torch.set_num_threads(1)
    vq, policy, _ = load_observer(level, beta, robot, vq_p, ob_p, static_bits)
    obs_core = ObserverCore(vq, policy)
    vq2, rb, _ = load_robot(vq_p, rb_p, robot)
    rob_core = RobotCore(vq2, rb)
    env = CartPoleEnv()
    obs_ms: list[float] = []
    rob_ms: list[float] = []
    lengths: list[int] = []
    steps = 0
    t0 = time.perf_counter()
    cpu0 = time.process_time()
    for e in range(episodes):
        env.reset(seed=seed + e)
        t, prev_action = 0, -1
        while True:
            s = env.state
            a = time.perf_counter()
            bits, payload = obs_core.step(e, t, float(s[0]), float(s[2]), prev_action)
            b = time.perf_counter()
            r = rob_core.receive(e, t, bits, payload)
            c = time.perf_counter()
            obs_ms.append(1e3 * (b - a))
            rob_ms.append(1e3 * (c - b))
            obs_core.robot_acted(e, t, r.action, bits=r.codebook_bits)
            env.step(r.action)
            t += 1
            steps += 1
            prev_action = r.action
            state = np.asarray(env.state)
            if bool(cartpole.terminated(state[None])[0]) or t >= cartpole.MAX_STEPS:
                break
        lengths.append(t)
    wall = time.perf_counter() - t0
    cpu_ms = 1e3 * (time.process_time() - cpu0) / steps
    return {"steps": steps, "wall_s": wall, "steps_per_second": steps / wall, "lengths": lengths,
            "cpu_ms_per_step": cpu_ms, "cpu_ms_per_step_by_process": {"in-process": cpu_ms},
            "observer_ms_p50": float(np.median(obs_ms)), "robot_ms_p50": float(np.median(rob_ms)),
            "observer_ms_p99": float(np.percentile(obs_ms, 99)), "robot_ms_p99": float(np.percentile(rob_ms, 99))}


def remote_system(episodes: int, seed: int, vq_p: Path, rb_p: Path, ob_p: Path | None,
                  static_bits: int) -> dict[str, Any]:
    """``envs.system.RemoteSystem`` at n = 1 (the training/eval pipeline)."""
    from dfc_ros.agents.observer import Observer, ObserverRuntime, StaticObserver
    from dfc_ros.agents.robot import Robot
    from dfc_ros.codec.vqvae import load_vqvae
    from dfc_ros.envs.system import RemoteSystem

    torch.set_num_threads(1)
    vq = load_vqvae(vq_p)
    system = RemoteSystem(1, seed, vq, Robot.load(rb_p))
    policy = StaticObserver(static_bits) if static_bits >= 0 else ObserverRuntime(Observer.load(ob_p))
    done_eps, steps = 0, 0
    t0 = time.perf_counter()
    with torch.inference_mode():
        while done_eps < episodes:
            z = system.observe()
            res = system.transmit(policy.choose(z))
            policy.robot_acted(res.action)
            steps += 1
            if res.done[0]:
                done_eps += 1
                policy.reset()
    wall = time.perf_counter() - t0
    return {"steps": steps, "wall_s": wall, "steps_per_second": steps / wall}


def processes(episodes: int, seed: int, vq_p: Path, rb_p: Path, ob_p: Path | None, level: str,
              beta: float, robot: str, static_bits: int, record: bool, domain_id: int | None,
              bag: Path | None, parallel: int | None = 1, executor: str | None = None) -> dict[str, Any]:
    """One lockstep ``run_system``; ``parallel`` / ``executor`` None: ``dfc run``'s defaults."""
    from dfc_ros.nodes.launch import RunConfig, run_system

    fields = {"executor": executor} if executor is not None else {}
    s = run_system(RunConfig(episodes=episodes, level=level, beta=beta, robot=robot, mode="lockstep",
                             seed=seed, static_bits=static_bits, domain_id=domain_id, vqvae_path=vq_p,
                             robot_path=rb_p, observer_path=ob_p, record=record, bag=bag,
                             parallel_episodes=parallel, **fields), print_summary=False)
    return {"steps": s["steps"], "wall_s": s["steps"] / s["steps_per_second"] if s["steps_per_second"] else 0.0,
            "steps_per_second": s["steps_per_second"], "lengths": s["episode_lengths"], "cpu_s": s["cpu_s"],
            "observer_ms_p50": s["observer_compute_ms"].get("p50", 0.0),
            "robot_ms_p50": s["robot_compute_ms"].get("p50", 0.0),
            "latency_ms_p50": s["latency_ms"].get("p50", 0.0),
            "latency_ms_p99": s["latency_ms"].get("p99", 0.0)}


def add_cpu_per_step(row: dict[str, Any], short: dict[str, Any]) -> None:
    """Each process's CPU ms per step of ``row``, less a 1-episode run's of the same setup
    (start-up, imports, model loading and discovery cancel out)."""
    d_steps = row["steps"] - short["steps"]
    by_proc = ({n: 1e3 * (row["cpu_s"][n] - short["cpu_s"].get(n, 0.0)) / d_steps for n in row["cpu_s"]}
               if d_steps else {})
    row["cpu_ms_per_step_by_process"] = by_proc
    row["cpu_ms_per_step"] = sum(by_proc.values())


def median_run(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The run with the median steps/s (the lower middle one of an even count), with every
    run's steps/s listed under ``steps_per_second_runs``."""
    row = dict(sorted(runs, key=lambda r: r["steps_per_second"])[(len(runs) - 1) // 2])
    row["steps_per_second_runs"] = [r["steps_per_second"] for r in runs]
    return row


def main(argv: list[str] | None = None) -> int:
    from dfc_ros import models_registry

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--level", default="C")
    ap.add_argument("--beta", type=float, default=0.1)
    ap.add_argument("--robot", default="robust")
    ap.add_argument("--static", type=int, default=-1, dest="static_bits")
    ap.add_argument("--vqvae-path", type=Path, default=None)
    ap.add_argument("--robot-path", type=Path, default=None)
    ap.add_argument("--observer-path", type=Path, default=None)
    ap.add_argument("--with-recorder", action="store_true", help="also run with the recorder (4 processes)")
    ap.add_argument("--bag", type=Path, default=None, help="bag path for the --with-recorder run")
    ap.add_argument("--domain-id", type=int, default=None)
    ap.add_argument("--executors", default="single,events",
                    help="comma-separated rclpy executors of the node processes (single, events)")
    ap.add_argument("--parallel", default="1,2",
                    help="comma-separated numbers of episodes in flight (dfc run --parallel)")
    ap.add_argument("--repeat", type=int, default=1,
                    help="run every process row this many times, interleaved (this machine's speed drifts); "
                         "the row reports the median run and lists all")
    ap.add_argument("--json", type=Path, default=None, dest="json_path")
    a = ap.parse_args(argv)
    try:
        vq_p = models_registry.require(a.vqvae_path or models_registry.vqvae_path(), "VQ-VAE")
        rb_p = models_registry.require(a.robot_path or models_registry.robot_path(a.robot), "robot")
        ob_p = None if a.static_bits >= 0 else models_registry.require(
            a.observer_path or models_registry.observer_path(a.level, a.beta, a.robot), "observer")
    except Exception as e:  # noqa: BLE001 - one line
        print(f"throughput: error: {e}", file=sys.stderr)
        return 2
    from dfc_ros.nodes.common import EXECUTORS

    executors = [x for x in a.executors.split(",") if x]
    if not executors or any(x not in EXECUTORS for x in executors):
        print(f"throughput: error: --executors takes a comma-separated subset of {', '.join(EXECUTORS)}",
              file=sys.stderr)
        return 2
    try:
        lanes = [int(k) for k in a.parallel.split(",") if k]
    except ValueError:
        lanes = []
    if not lanes or min(lanes) < 1:
        print("throughput: error: --parallel takes comma-separated integers >= 1", file=sys.stderr)
        return 2
    if a.repeat < 1:
        print("throughput: error: --repeat must be >= 1", file=sys.stderr)
        return 2
    common = (a.episodes, a.seed, vq_p, rb_p, ob_p)
    rows: dict[str, dict[str, Any]] = {}
    proc_rows: dict[str, dict[str, Any]] = {}
    runs: dict[tuple[str, int], list[dict[str, Any]]] = {(ex, k): [] for ex in executors for k in lanes}
    shorts: dict[tuple[str, int], dict[str, Any]] = {}
    in_process_runs: list[dict[str, Any]] = []
    default_runs: list[dict[str, Any]] = []
    default_short: dict[str, Any] | None = None
    for _ in range(a.repeat):
        for ex, k in runs:
            if (ex, k) not in shorts:
                # A 1-episode run first: subtracting its CPU from the long runs' leaves the CPU the
                # processes spend per step (start-up, imports, model loading and discovery cancel out).
                shorts[ex, k] = processes(1, *common[1:], a.level, a.beta, a.robot, a.static_bits, False,
                                          a.domain_id, None, k, ex)
            runs[ex, k].append(processes(*common, a.level, a.beta, a.robot, a.static_bits, False,
                                         a.domain_id, None, k, ex))
        # `dfc run` as a user starts it: its default executor and episodes in flight, recording.
        if default_short is None:
            default_short = processes(1, *common[1:], a.level, a.beta, a.robot, a.static_bits, True, a.domain_id,
                                      a.bag, None, None)
        default_runs.append(processes(*common, a.level, a.beta, a.robot, a.static_bits, True, a.domain_id,
                                      a.bag, None, None))
        in_process_runs.append(in_process(*common, a.level, a.beta, a.robot, a.static_bits))
    for (ex, k), done in runs.items():
        for row in done:
            add_cpu_per_step(row, shorts[ex, k])
            row["executor"], row["parallel_episodes"] = ex, k
        row = median_run(done)
        in_flight = "" if k == 1 else f", {k} episodes in flight"
        proc_rows[f"{ex}, {k}"] = rows[f"processes (sim+observer+robot), {ex} executor{in_flight}"] = row
    for ex in executors:
        if a.with_recorder:
            rows[f"processes + recorder, {ex} executor"] = processes(*common, a.level, a.beta, a.robot,
                                                                     a.static_bits, True, a.domain_id, a.bag,
                                                                     1, ex)
    for row in default_runs:
        assert default_short is not None
        add_cpu_per_step(row, default_short)  # the recorder's share included
    default_row = rows["dfc run defaults (+ recorder)"] = median_run(default_runs)
    inp = rows["in-process (same per-step code)"] = median_run(in_process_runs)
    rows["RemoteSystem n=1"] = remote_system(*common, a.static_bits)

    best = max(proc_rows, key=lambda key: proc_rows[key]["steps_per_second"])
    proc = proc_rows[best]
    result = {
        "episodes": a.episodes,
        "repeat": a.repeat,
        "models": {"vqvae": str(vq_p), "robot": str(rb_p),
                   "observer": str(ob_p) if ob_p else f"static {a.static_bits}"},
        "cpu_count": os.cpu_count(),
        "load_average": os.getloadavg(),
        "rows": rows,
        "fastest_executor": proc["executor"],
        "fastest_parallel_episodes": proc["parallel_episodes"],
        "best_processes_steps_per_second": proc["steps_per_second"],
        "ratio_processes_to_in_process": proc["steps_per_second"] / inp["steps_per_second"],
        "ratio_by_setup": {key: r["steps_per_second"] / inp["steps_per_second"] for key, r in proc_rows.items()},
        "ratio_dfc_run_defaults_to_in_process": default_row["steps_per_second"] / inp["steps_per_second"],
        "same_episode_lengths": all(r["lengths"] == inp["lengths"] for r in [*proc_rows.values(), default_row]),
        "observer_ms_p50": inp["observer_ms_p50"],
        "robot_ms_p50": inp["robot_ms_p50"],
    }
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"Lockstep throughput, {a.episodes} episodes ({proc['steps']} steps), "
                    f"load avg {result['load_average'][0]:.2f} on {os.cpu_count()} CPUs")
    for col in ("setup", "env steps/s", "steps", "observer ms p50", "robot ms p50", "CPU ms/step (all processes)",
                "steps/s if all CPUs were busy"):
        t.add_column(col, justify="left" if col == "setup" else "right")
    for name, r in rows.items():
        cpu = r.get("cpu_ms_per_step")
        t.add_row(name, f"{r['steps_per_second']:.0f}", str(r["steps"]),
                  f"{r['observer_ms_p50']:.3f}" if "observer_ms_p50" in r else "-",
                  f"{r['robot_ms_p50']:.3f}" if "robot_ms_p50" in r else "-",
                  f"{cpu:.2f}" if cpu else "-",
                  f"{1e3 * (os.cpu_count() or 1) / cpu:.0f}" if cpu else "-")
    Console().print(t)
    for name, r in rows.items():
        if r.get("cpu_ms_per_step_by_process"):
            print(f"CPU ms per step, {name}: " + ", ".join(
                f"{n} {v:.2f}" for n, v in sorted(r["cpu_ms_per_step_by_process"].items())))
    if a.repeat > 1:
        for name, r in rows.items():
            if "steps_per_second_runs" in r:
                print(f"steps/s of the {a.repeat} runs, {name}: "
                      + ", ".join(f"{v:.0f}" for v in r["steps_per_second_runs"]))
    print(f"processes ({proc['executor']} executor, {proc['parallel_episodes']} in flight: the fastest) / "
          f"in-process = {result['ratio_processes_to_in_process']:.2f}; "
          f"same episode lengths: {result['same_episode_lengths']}; "
          f"state->action latency p50 {proc['latency_ms_p50']:.2f} ms")
    print(f"dfc run defaults (recording) / in-process = {result['ratio_dfc_run_defaults_to_in_process']:.2f}")
    if a.json_path:
        a.json_path.parent.mkdir(parents=True, exist_ok=True)
        a.json_path.write_text(json.dumps(result, indent=2, default=float) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
