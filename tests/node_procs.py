"""Helpers for tests that start dfc node processes themselves (fault injection, start order):
tiny random models, node processes with their logs in files, an in-process ROS peer.

Every process gets ``child_env(domain)``: localhost-only discovery on the test's own domain.
Logs go to files, not pipes: a node that logs a lot (rejected messages) must never block on
a full pipe that the test is not reading.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parents[1]


def make_tiny_models(directory: Path, seed: int = 1) -> dict[str, Path]:
    """Random-weight VQ-VAE, robot and observer checkpoints (the plumbing needs no training)."""
    import torch

    from dfc_ros import checkpoint
    from dfc_ros.agents.observer import Observer, ObserverSpec
    from dfc_ros.agents.robot import Robot, RobotSpec
    from dfc_ros.codec.vqvae import VQVAE

    directory.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    paths = {"vqvae": directory / "vqvae", "robot": directory / "robot_robust",
             "observer": directory / "observer_C"}
    checkpoint.save(VQVAE(), paths["vqvae"], {})
    checkpoint.save(Robot(RobotSpec("robust")), paths["robot"], RobotSpec("robust"))
    checkpoint.save(Observer(ObserverSpec("C", 0.1)), paths["observer"], ObserverSpec("C", 0.1))
    return paths


class NodeProc:
    """One node process (``python -m dfc_ros.nodes.<node>_node``) with its log and stats files."""

    def __init__(self, node: str, domain: int, workdir: Path, tag: str | None = None,
                 netns: str | None = None, env: dict[str, str] | None = None, **params: Any) -> None:
        from dfc_ros.nodes.common import child_env
        from dfc_ros.nodes.launch import node_command

        self.node = node
        self.name = tag or node
        self.log = workdir / f"{self.name}.log"
        self.stats_path = workdir / f"{self.name}.json"
        self.stats_path.unlink(missing_ok=True)
        params = {"domain_id": domain, "stats_json": self.stats_path, **params}
        self.cmd = node_command(node, params, sys.executable)
        if netns is not None:  # a "host" of the test's own (tests/netns.py)
            self.cmd = ["ip", "netns", "exec", netns, *self.cmd]
        with open(self.log, "wb") as log:
            self.proc = subprocess.Popen(self.cmd, cwd=REPO_ROOT, env={**child_env(domain), **(env or {})},
                                         stdout=log, stderr=subprocess.STDOUT,
                                         stdin=subprocess.DEVNULL, start_new_session=True)

    def text(self) -> str:
        try:
            return self.log.read_text(errors="replace")
        except OSError:
            return ""

    def alive(self) -> bool:
        return self.proc.poll() is None

    def wait_log(self, needle: str, timeout: float) -> None:
        """Until ``needle`` is in the log (the node reached that point)."""
        deadline = time.monotonic() + timeout
        while needle not in self.text():
            if not self.alive():
                raise AssertionError(f"{self.name} exited (rc={self.proc.returncode}) before "
                                     f"logging {needle!r}:\n{self.text()[-3000:]}")
            if time.monotonic() > deadline:
                raise AssertionError(f"{self.name} did not log {needle!r} within {timeout:g} s:\n"
                                     f"{self.text()[-3000:]}")
            time.sleep(0.05)

    def kill9(self) -> None:
        """SIGKILL: no handler, no flush, no clean-up (a crash)."""
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)

    def stacks(self) -> str:
        """Ask a running node where it is: SIGUSR1 makes it print every thread's Python stack
        (``faulthandler``, registered by every node's main); returns the log's tail after it."""
        if self.alive():
            self.proc.send_signal(signal.SIGUSR1)
            time.sleep(1.0)
        return self.text()[-6000:]

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 20.0) -> int:
        """Signal the process (if still running) and wait; SIGKILL after ``timeout``."""
        if self.alive():
            self.proc.send_signal(sig)
        try:
            code = self.proc.wait(timeout)
            self.warn_if_cut_short()
            return code
        except subprocess.TimeoutExpired:
            where = self.stacks()
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(f"{self.name} did not stop within {timeout:g} s:\n{where}") from None

    def wait(self, timeout: float) -> int:
        try:
            code = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{self.name} still running after {timeout:g} s:\n"
                                 f"{self.stacks()}") from None
        self.warn_if_cut_short()
        return code

    def warn_if_cut_short(self) -> None:
        """A node whose shutdown its ExitWatchdog had to cut short passes (its work was done),
        but the test run says so, with the stacks, so that a stuck teardown stays visible."""
        from dfc_ros.nodes.process import cut_short_at

        text = self.text()
        at = cut_short_at(text)
        if at >= 0:
            warnings.warn(f"{self.name}: {text[max(0, at - 200):][:4000]}", stacklevel=3)

    def stats(self) -> dict[str, Any]:
        return json.loads(self.stats_path.read_text())


def stop_together(procs: list[NodeProc], sig: int = signal.SIGTERM, timeout: float = 20.0) -> dict[str, int]:
    """Signal every process at once (each may wait for its last acknowledgements), then wait
    for each; returns the exit codes by name."""
    for p in procs:
        if p.alive():
            p.proc.send_signal(sig)
    return {p.name: p.wait(timeout) for p in procs}


def exit_report(codes: dict[str, int], procs: list[NodeProc]) -> str:
    """An assertion message for ``codes``: each non-zero exit's code and its log's tail."""
    return f"{codes}" + "".join(f"\n--- {p.name} (exit {codes[p.name]}), end of its log:\n{p.text()[-3000:]}"
                                for p in procs if codes.get(p.name, 0) != 0)


def stop_all(procs: list[NodeProc], timeout: float = 20.0) -> None:
    """Best-effort clean-up for a ``finally``: SIGTERM all, then SIGKILL what is left."""
    for p in procs:
        if p.alive():
            p.proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout
    for p in procs:
        try:
            p.proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.proc.kill()
            p.proc.wait()


def wait_until(predicate: Callable[[], bool], timeout: float, what: str,
               procs: list[NodeProc] = (), step: Callable[[], None] | None = None,
               show: list[NodeProc] = ()) -> None:
    """Poll ``predicate`` (calling ``step`` between polls, e.g. a spin); fail on timeout or
    when one of ``procs`` died. A timeout shows the last output of ``procs`` and ``show``."""
    deadline = time.monotonic() + timeout
    while not predicate():
        for p in procs:
            if not p.alive():
                raise AssertionError(f"{p.name} exited (rc={p.proc.returncode}) while waiting for "
                                     f"{what}:\n{p.text()[-3000:]}")
        if time.monotonic() > deadline:
            tails = "".join(f"\n--- {p.name} (alive: {p.alive()}), last output and stacks:\n"
                            f"{p.stacks()[-4000:]}" for p in [*procs, *show])
            raise AssertionError(f"timed out ({timeout:g} s) waiting for {what}{tails}")
        if step is not None:
            step()
        else:
            time.sleep(0.05)


class Peer:
    """An rclpy node in the test process on its own context (``domain``)."""

    def __init__(self, domain: int, name: str = "test_peer") -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, context=self.ctx, start_parameter_services=False)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)

    def spin(self, timeout: float = 0.02) -> None:
        self.executor.spin_once(timeout_sec=timeout)

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.spin(0.02)

    def close(self) -> None:
        try:
            self.executor.shutdown(timeout_sec=0.0)
            self.node.destroy_node()
        finally:
            self.ctx.try_shutdown()
