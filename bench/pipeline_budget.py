"""How long a scope takes with its stage groups on N workers, from a run's measured stage times.

A resumed run's wall time says little (it skips what is made), but its results file keeps every
model's own training time (``train_seconds_by_model``) and every evaluation's
(``eval_seconds_by_name``). This sums them per stage group and replays a
group-by-group scheduler (``group_order`` / ``next_group`` over N workers, as ``--workers`` did) with those
durations: the shared stages (VQ-VAE, robust robot, estimator, its 6-bit reference) one after
another, then the groups. Process start-up and data collection are not in the stage times, so
the result is a lower bound for a run at that run's machine speed.

    .venv/bin/python bench/pipeline_budget.py results/pipeline_core_shipped.json
    .venv/bin/python bench/pipeline_budget.py results/pipeline_core_shipped.json \
        --only C,statics,voi,B,C-replica,A,paper,A-distortion,B-distortion,B-estimate
"""

from __future__ import annotations

import argparse
import heapq
import json
import re
import sys
from collections.abc import Sequence
from pathlib import Path

from dfc_ros.train.pipeline import STAGE_GROUPS

# Rough minutes of each stage group in the full preset here, in a 1-thread process beside
# another (from the lanes of results/pipeline_core_shipped.json where that run made the group
# whole, else from results/pipeline_core.json; A-distortion estimated): only to order ``group_order``
# (the order the old ``--workers`` lanes took the groups in, which ``makespan`` replays). action:
# its two evaluations' times in dfc_ros/models/eval/action*_robust.json.
GROUP_MINUTES = {"C": 16.5, "statics": 18, "voi": 5, "action": 2, "B": 32, "C-replica": 10, "A-distortion": 40,
                 "B-distortion": 15, "B-estimate": 30, "jpeg": 73, "A": 38, "paper": 16.5,
                 "neural-codec": 103, "jpeg-dynamic": 61, "paper-retrained": 109}


# A group that fine-tunes another group's robot starts once that group is done (the stage table's
# needs say so: ``pipeline.group_needs``).
GROUP_NEEDS = {"neural-codec": ("jpeg",), "jpeg-dynamic": ("jpeg",)}  # both start from robot_jpeg


def _path_minutes(group: str) -> float:
    """``GROUP_MINUTES`` of ``group`` and of the longest chain of groups that need it."""
    after = [g for g, needs in GROUP_NEEDS.items() if group in needs]
    return GROUP_MINUTES[group] + max(map(_path_minutes, after), default=0.0)


def group_order(groups: Sequence[str]) -> list[str]:
    """The order in which the workers take ``groups``: the longest first (``GROUP_MINUTES``,
    counting the groups that wait for a group as its own), so that the last to start are short
    and the workers finish close together; a group comes after the groups it needs."""
    return sorted(groups, key=lambda g: (-_path_minutes(g), -GROUP_MINUTES[g], STAGE_GROUPS.index(g)))


def next_group(queue: Sequence[str], running: Sequence[str]) -> str | None:
    """The first group of ``queue`` that needs no group still queued or running (None: all wait)."""
    unfinished = {*queue, *running}
    return next((g for g in queue if not unfinished & set(GROUP_NEEDS.get(g, ()))), None)


SHARED = ("vqvae", "robot_robust", "estimator", "estimator_for_static6")

# (pattern searched in the name, group), the first match wins: the groups' checkpoint and
# evaluation names as ``train/pipeline.py`` writes them.
GROUP_PATTERNS = (
    (rf"^({'|'.join(SHARED)})$", "shared"),
    (r"jpeg_dynamic", "jpeg-dynamic"),
    (r"^jpeg|^robot_jpeg$", "jpeg"),
    (r"neural", "neural-codec"),
    (r"retrained|^robot_paper\dbit$", "paper-retrained"),
    (r"^(robot_paper|static\d_paper)$", "paper"),
    (r"^(static|estimator_for_static)", "statics"),
    (r"^voi", "voi"),
    (r"^action", "action"),
    (r"_A_.*_distortion", "A-distortion"),
    (r"_B_.*_distortion", "B-distortion"),
    (r"_estimate", "B-estimate"),
    (r"_replica", "C-replica"),
    (r"^observer_A_", "A"),
    (r"_B_", "B"),  # observers and their adapted estimators
    (r"^observer_C_", "C"),
)


def stage_group(name: str) -> str:
    """The stage group (or "shared") a checkpoint or evaluation name of a pipeline run belongs to."""
    group = next((g for pattern, g in GROUP_PATTERNS if re.search(pattern, name)), None)
    if group is None:
        raise ValueError(f"no stage group for {name!r}")
    return group


def group_minutes(run: dict) -> dict[str, float]:
    minutes: dict[str, float] = {}
    for times in (run["train_seconds_by_model"], run["eval_seconds_by_name"]):
        for name, seconds in times.items():
            g = stage_group(name)
            minutes[g] = minutes.get(g, 0.0) + seconds / 60
    return minutes


def makespan(minutes: dict[str, float], groups: list[str], workers: int) -> float:
    """Minutes until the last group ends when ``workers`` processes take ``groups`` as
    the old ``--workers`` lanes did (the order of ``group_order``, a group only after those it needs)."""
    queue, running, now = group_order(groups), [], 0.0  # running: heap of (end, group)
    while queue or running:
        pick = next_group(queue, [g for _, g in running]) if len(running) < workers else None
        if pick is not None:
            queue.remove(pick)
            heapq.heappush(running, (now + minutes.get(pick, 0.0), pick))
            continue
        now, _ = heapq.heappop(running)
    return now


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("results", type=Path, help="a pipeline results file (train_seconds_by_model, eval_seconds_by_name)")
    ap.add_argument("--only", default="", help="comma-separated stage groups (default: every group the run made)")
    ap.add_argument("--workers", type=int, default=2, help="processes taking the groups")
    args = ap.parse_args(argv)
    try:
        run = json.loads(args.results.read_text())
        minutes = group_minutes(run)
    except (OSError, ValueError, KeyError) as e:
        print(f"pipeline_budget: cannot read {args.results}: {e}", file=sys.stderr)
        return 2
    groups = [g for g in args.only.split(",") if g] or [g for g in STAGE_GROUPS if g in minutes]
    unknown = sorted(set(groups) - set(STAGE_GROUPS))
    if unknown or args.workers < 1:
        print(f"pipeline_budget: unknown group(s) {unknown} or --workers < 1", file=sys.stderr)
        return 2
    shared = minutes.get("shared", 0.0)
    for g in sorted(groups, key=lambda g: -minutes.get(g, 0.0)):
        print(f"{g:16s} {minutes.get(g, 0.0):6.1f} min")
    span = makespan(minutes, groups, args.workers)
    total = sum(minutes.get(g, 0.0) for g in groups)
    print(f"groups: {total:.1f} min in all; {args.workers} worker(s): {span:.1f} min")
    print(f"shared stages: {shared:.1f} min; total at least {shared + span:.1f} min ({(shared + span) / 60:.2f} h)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
