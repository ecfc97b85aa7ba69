"""How long a scope of ``dfc pipeline`` takes on N CPUs, from a run's recorded stage times.

A resumed run's wall time says little (it skips what is made), but its results file keeps every
model's own training time (``train_seconds_by_model``) and every evaluation's
(``eval_seconds_by_name``): ``ray_engine.recorded_seconds`` turns them into seconds per stage
of the stage table. This replays what the Ray engine does with those durations
(``ray_engine.execute``): every stage is submitted once the stages it needs are done, the ready
ones longest chain of recorded time first (``ray_engine.priorities``), and starts when the CPUs
it asks for (``Stage.cpus``) are free. It prints the makespan (and, to compare, the makespan
with the ready stages in table order), the two lower bounds (the longest chain of needs; all
CPU-seconds / N) and the stages on the critical chain. Process start-up and data collection are not in the
stage times, so the result is a lower bound for a run at the recording machine's speed.

    .venv/bin/python bench/pipeline_budget.py results/eval.json --cpus 2  # a plain run
    .venv/bin/python bench/pipeline_budget.py results/eval.json --baselines  # every group
"""

from __future__ import annotations

import argparse
import heapq
import json
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

from dfc_ros.train.pipeline import Stage, run_groups, stage_table
from dfc_ros.train.ray_engine import by_priority, priorities, recorded_seconds


def selected(stages: Sequence[Stage], only: Sequence[str]) -> list[Stage]:
    """The stages a run with ``--only only`` selects (``pipeline.Runner``'s rule)."""
    return [s for s in stages if not only or not s.groups or set(s.groups) & set(only)]


def replay(stages: Sequence[Stage], seconds: dict[str, float], cpus: int,
           prioritized: bool = True) -> tuple[float, dict[str, float]]:
    """Makespan (s) of ``stages`` on ``cpus`` CPUs as the Ray engine schedules them, and each
    stage's start time. A stage without a recorded time takes 0 s. ``prioritized=False``: the
    ready stages in table order instead of longest chain first."""
    names = {s.name for s in stages}
    chain = priorities(stages, seconds) if prioritized else {}
    needs = {s.name: [n for n in s.needs if n in names] for s in stages}
    done: set[str] = set()
    submitted: list[Stage] = []  # ready, waiting for CPUs, in submission order
    running: list[tuple[float, int, str, int]] = []  # heap of (end, tiebreak, name, cpus)
    start: dict[str, float] = {}
    free, now, k = cpus, 0.0, 0
    todo = list(stages)
    while todo or submitted or running:
        for s in [s for s in todo if all(n in done for n in needs[s.name])]:
            todo.remove(s)
            submitted.append(s)
        submitted = by_priority(submitted, chain)
        for s in list(submitted):  # in that order, as CPUs allow
            if min(s.cpus, cpus) <= free:
                submitted.remove(s)
                free -= min(s.cpus, cpus)
                start[s.name] = now
                heapq.heappush(running, (now + seconds.get(s.name, 0.0), k, s.name, min(s.cpus, cpus)))
                k += 1
        if not running:
            break
        now, _, name, c = heapq.heappop(running)
        done.add(name)
        free += c
    return now, start


def critical_chain(stages: Sequence[Stage], seconds: dict[str, float]) -> tuple[float, list[str]]:
    """The longest chain of needs (s) with unlimited CPUs, and its stages."""
    names = {s.name for s in stages}
    best: dict[str, tuple[float, list[str]]] = {}
    for s in stages:  # table order: every stage after the stages it needs
        before = max((best[n] for n in s.needs if n in names), default=(0.0, []), key=lambda b: b[0])
        best[s.name] = (before[0] + seconds.get(s.name, 0.0), [*before[1], s.name])
    return max(best.values(), key=lambda b: b[0], default=(0.0, []))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("results", type=Path, help="a pipeline results file (train_seconds_by_model, eval_seconds_by_name)")
    ap.add_argument("--only", default="", help="comma-separated stage groups (default: a plain dfc pipeline's)")
    ap.add_argument("--baselines", action="store_true", help="also the baseline groups, as dfc pipeline --baselines")
    ap.add_argument("--cpus", type=int, default=2, help="CPUs of the Ray instance")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (and CPUs) of the shared stages")
    args = ap.parse_args(argv)
    try:
        run = json.loads(args.results.read_text())
        only = run_groups(args.only.split(",") if args.only else None, args.baselines, trains=True) or []
    except (OSError, ValueError) as e:
        print(f"pipeline_budget: {args.results}: {e}", file=sys.stderr)
        return 2
    if args.cpus < 1 or args.threads < 1:
        print("pipeline_budget: --cpus and --threads must be >= 1", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        stages = selected(stage_table("full", Path(tmp), threads=args.threads), only)
    seconds = recorded_seconds(stages, run)
    missing = [s.name for s in stages if s.name not in seconds and (s.train is not None or s.evaluations)]
    span, _ = replay(stages, seconds, args.cpus)
    chain_s, chain = critical_chain(stages, seconds)
    cpu_s = sum(seconds.get(s.name, 0.0) * min(s.cpus, args.cpus) for s in stages)
    print(f"{len(stages)} stages, {len(seconds)} with recorded times ({cpu_s / 3600:.2f} CPU-h)")
    if missing:
        print(f"no recorded time (taken as 0 s): {', '.join(missing)}")
    print(f"critical chain {chain_s / 60:.1f} min: {' -> '.join(chain)}")
    print(f"lower bounds: chain {chain_s / 60:.1f} min, CPU-seconds / {args.cpus} {cpu_s / args.cpus / 60:.1f} min")
    table_order, _ = replay(stages, seconds, args.cpus, prioritized=False)
    print(f"replayed on {args.cpus} CPU(s): {span / 60:.1f} min ({span / 3600:.2f} h); "
          f"ready stages in table order: {table_order / 60:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
