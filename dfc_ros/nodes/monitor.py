"""Resident memory of a run's node processes, sampled from /proc (Linux), for soak runs.

The node processes of one run are found by module name and ``--domain-id`` (every run has its
own domain), so no process bookkeeping is needed from the orchestrator.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from dfc_ros.nodes.launch import NODES


def node_pids(domain: int) -> dict[str, int]:
    """PIDs of this run's node processes (found by module name and ``--domain-id``)."""
    out = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            args = [a.decode(errors="replace") for a in Path(f"/proc/{entry}/cmdline").read_bytes().split(b"\0")]
        except OSError:
            continue
        if "--domain-id" not in args or args[args.index("--domain-id") + 1] != str(domain):
            continue
        for name in NODES:
            if f"dfc_ros.nodes.{name}_node" in args:
                out[name] = int(entry)
    return out


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


class RssSampler(threading.Thread):
    """Every ``period_s``, the RSS of each node process of ``domain``: ``samples[node]`` is a
    list of (seconds since the sampler started, MB)."""

    def __init__(self, domain: int, period_s: float = 1.0):
        super().__init__(daemon=True)
        self.domain, self.period_s = domain, period_s
        self.samples: dict[str, list[tuple[float, float]]] = {}
        self.stop = threading.Event()
        self.t0 = time.monotonic()
        self.unix_t0 = time.time()  # the same instant on the wall clock, which the sim's stats use

    def run(self) -> None:
        while not self.stop.wait(self.period_s):
            for name, pid in node_pids(self.domain).items():
                mb = rss_mb(pid)
                if mb is not None:
                    self.samples.setdefault(name, []).append((time.monotonic() - self.t0, mb))

    def window(self, summary: dict[str, Any]) -> tuple[float, float]:
        """The run's episodes (its summary's ``episodes_unix_s``) in this sampler's seconds."""
        start, end = summary["episodes_unix_s"]
        if start is None or end is None:
            raise ValueError("the run summary has no episode window (the sim did not finish)")
        return start - self.unix_t0, end - self.unix_t0


def growth(samples: list[tuple[float, float]], steps: int, window: tuple[float, float]) -> dict[str, float]:
    """Memory growth while the episodes ran: the slope of a line fitted to the RSS samples of
    the second half of ``window`` (start, end; the first half holds the last of the model
    loading and DDS discovery, and nothing of the shutdown), per 1000 of the run's ``steps``."""
    start, end = window
    t = np.array([s[0] for s in samples])
    mb = np.array([s[1] for s in samples])
    half = (t >= 0.5 * (start + end)) & (t <= end)
    slope = float(np.polyfit(t[half], mb[half], 1)[0]) if half.sum() >= 3 else 0.0  # MB/s
    steps_per_s = steps / (end - start) if end > start else 0.0
    fitted = mb[half] if half.any() else np.zeros(1)
    return {"rss_mid_mb": float(fitted[0]), "rss_end_mb": float(fitted[-1]), "rss_peak_mb": float(mb.max()),
            "mb_per_1000_steps": 1000 * slope / steps_per_s if steps_per_s else 0.0, "samples": int(half.sum())}
