"""What a dfc node process needs that is not ROS: its command line, its stats file and timing
samples, and the watchdog that bounds its shutdown. Importing this module does not import rclpy
(the launcher and the bag tools use it too)."""

from __future__ import annotations

import argparse
import ctypes
import faulthandler
import json
import os
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn

from dfc_ros.bag.traffic import wire_size as wire_size  # the nodes' traffic counters' size

MODES: tuple[str, ...] = ("lockstep", "realtime")  # how the sim steps: see sim_node


def _bool(text: str) -> bool:
    t = str(text).strip().lower()
    if t in ("1", "true", "yes", "on"):
        return True
    if t in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")


def parse_node_args(prog: str, summary: str, parameters: dict[str, tuple[Any, str]],
                    argv: Sequence[str] | None) -> tuple[argparse.Namespace, list[str]]:
    """One ``--flag`` per ROS parameter (same name, dashes) + ``--domain-id``; everything from
    ``--ros-args`` on is left for rclpy."""
    parser = argparse.ArgumentParser(prog=prog, description=summary,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--domain-id", type=int, default=None,
                        help="ROS_DOMAIN_ID (default: environment, else 0)")
    for name, (default, help_text) in parameters.items():
        kind = _bool if isinstance(default, bool) else type(default)
        parser.add_argument(f"--{name.replace('_', '-')}", dest=name, type=kind, default=None,
                            help=f"{help_text} (default {default!r})".replace("%", "%%"))  # argparse formats help
    raw = list(sys.argv[1:] if argv is None else argv)
    if "--ros-args" in raw:
        cut = raw.index("--ros-args")
        raw, ros_args = raw[:cut], raw[cut:]
    else:
        ros_args = []
    return parser.parse_args(raw), ros_args


def is_loopback(host: str) -> bool:
    """Whether every address ``host`` names is a loopback one (``localhost`` resolved)."""
    import ipaddress
    import socket

    try:
        infos = socket.getaddrinfo(host, None)
    except OSError:
        return False
    return bool(infos) and all(ipaddress.ip_address(i[4][0]).is_loopback for i in infos)


def write_json_atomic(path: str | os.PathLike[str], data: Any) -> None:
    """Write JSON via a temporary file + rename (a reader never sees half a file)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=float) + "\n")
    tmp.replace(p)


def percentiles(samples: Sequence[float], qs: Sequence[float] = (50, 99)) -> dict[str, float]:
    """``{"n", "p50", "p99", "mean", "max"}`` of ``samples`` (zeros when empty)."""
    import numpy as np

    if len(samples) == 0:
        return {"n": 0, **{f"p{q:g}": 0.0 for q in qs}, "mean": 0.0, "max": 0.0}
    a = np.asarray(samples, dtype=np.float64)
    out: dict[str, float] = {"n": int(a.size)}
    for q in qs:
        out[f"p{q:g}"] = float(np.percentile(a, q))
    out["mean"] = float(a.mean())
    out["max"] = float(a.max())
    return out


class SampleWindow:
    """The last ``capacity`` timing samples in a preallocated ring buffer.

    A node that runs for days must not grow: plain lists of per-step timings did (32 bytes a
    sample, per list). Percentiles in the stats are then over the most recent samples;
    ``count`` is the number ever added.
    """

    def __init__(self, capacity: int = 100_000) -> None:
        import numpy as np

        self._buf = np.zeros(capacity, dtype=np.float64)
        self.count = 0

    def append(self, value: float) -> None:
        self._buf[self.count % len(self._buf)] = value
        self.count += 1

    def values(self) -> Any:
        """The retained samples (unordered once the buffer has wrapped)."""
        return self._buf[: min(self.count, len(self._buf))]

    def __len__(self) -> int:
        return min(self.count, len(self._buf))


# A stopping node's spin ends within its poll (0.1 s) of SIGTERM, and its wait for
# acknowledgements (ack_timeout_s) and DDS teardown normally take well under a second. Once, on
# CI, a robot was still running 20 s after SIGTERM with its work done; ExitWatchdog bounds each
# phase by this much (beyond ack_timeout_s), under dfc run's STOP_GRACE_S before SIGKILL.
TEARDOWN_LIMIT_S: float = 6.0
# What ExitWatchdog prints when it fires (the run summary and the tests look for it in the logs).
CUT_SHORT_MARK: str = " did not finish within "
# What faulthandler prints when the exit backstop's stack dump fires (dump_traceback_later).
BACKSTOP_MARK: str = "Timeout (0:"


def cut_short_at(log: str) -> int:
    """Where in a node's log its shutdown was cut short (the watchdog's or the backstop's
    mark), else -1."""
    found = [i for i in (log.find(CUT_SHORT_MARK), log.find(BACKSTOP_MARK)) if i >= 0]
    return min(found, default=-1)


class ExitWatchdog:
    """Ends the process if a phase of its shutdown outlives a deadline: prints which phase and
    every thread's stack (where it was stuck) to stderr, then ``os._exit`` with the node's own
    exit code (``exit_code``: 1 until the node has one; only the clean-up is cut short).

    :meth:`watch_signals` arms it when SIGINT/SIGTERM arrives even while the main thread is
    stuck in C code (where no Python signal handler can run): the signal's wakeup byte
    (``signal.set_wakeup_fd``) is read by a thread of its own.
    """

    def __init__(self, prog: str) -> None:
        self.prog = prog
        self.exit_code = 1
        self._timer: threading.Timer | None = None
        self._lock = threading.Lock()

    def arm(self, seconds: float, phase: str) -> None:
        """(Re)start the countdown for ``phase``."""
        with self._lock:
            self._arm(seconds, phase)

    def _arm(self, seconds: float, phase: str) -> None:
        if self._timer is not None:
            self._timer.cancel()
        self._timer = threading.Timer(seconds, self._fire, args=(seconds, phase))
        self._timer.daemon = True
        self._timer.start()

    def watch_signals(self, seconds: float = TEARDOWN_LIMIT_S,
                      phase: str = "the spin's end after the stop signal") -> None:
        """On the first SIGINT/SIGTERM, arm ``seconds`` for ``phase`` unless a later phase
        was armed already (main thread only; the Python handlers stay as they are)."""
        import socket

        if threading.current_thread() is not threading.main_thread():
            return  # signals reach the main thread only; its own handlers are not ours to watch
        receive, send = socket.socketpair()
        send.setblocking(False)
        signal.set_wakeup_fd(send.fileno(), warn_on_full_buffer=False)
        self._wakeup = (receive, send)  # kept alive with the watchdog

        def wait_for_stop_signal() -> None:
            while True:
                data = receive.recv(64)
                if not data:
                    return
                if any(b in (signal.SIGINT, signal.SIGTERM) for b in data):
                    with self._lock:
                        if self._timer is None:
                            self._arm(seconds, phase)
                    return

        threading.Thread(target=wait_for_stop_signal, name="exit-watchdog", daemon=True).start()

    def teardown(self, exit_code: int) -> None:
        """The node's work is done (stats written, exit code known): bound what is left, the
        DDS teardown (TEARDOWN_LIMIT_S) and the process exit (:meth:`backstop`, 2 s later)."""
        self.exit_code = int(exit_code)
        _flush_std_streams()  # the backstop's _exit flushes nothing
        self.arm(TEARDOWN_LIMIT_S, "the DDS teardown")
        self.backstop(TEARDOWN_LIMIT_S + 2.0, self.exit_code)

    @staticmethod
    def backstop(seconds: float, exit_code: int) -> None:
        """End the process with ``exit_code`` if it still runs ``seconds`` from now, even
        where no Python thread can run: the DDS teardown's C++ calls hold the GIL (a Fast DDS
        teardown once hung so after a peer was killed), and Python's finalization stops the
        watchdog's thread (Fast DDS's static destructors have hung processes at exit,
        eProsima/Fast-DDS#1921). A POSIX timer's own thread calls ``_exit(exit_code)``;
        ``faulthandler``'s C thread prints every Python stack half a second before."""
        faulthandler.dump_traceback_later(max(0.5, seconds - 0.5))
        _native_exit_timer(seconds, exit_code)

    def _fire(self, seconds: float, phase: str) -> None:
        print(f"{self.prog}: {phase}{CUT_SHORT_MARK}{seconds:g} s; exiting "
              f"(code {self.exit_code}). Where each thread was:", file=sys.stderr, flush=True)
        faulthandler.dump_traceback(sys.stderr, all_threads=True)
        exit_process(self.exit_code)


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


class _SigevThread(ctypes.Structure):
    _fields_ = [("function", ctypes.c_void_p), ("attribute", ctypes.c_void_p)]


class _SigevUnion(ctypes.Union):
    _fields_ = [("pad", ctypes.c_int * 12), ("tid", ctypes.c_int), ("thread", _SigevThread)]


class _Sigevent(ctypes.Structure):  # Linux's struct sigevent (64 bytes)
    _fields_ = [("value", ctypes.c_void_p), ("signo", ctypes.c_int), ("notify", ctypes.c_int),
                ("un", _SigevUnion)]


_SIGEV_THREAD = 2
_CLOCK_MONOTONIC = 1


def _native_exit_timer(seconds: float, exit_code: int) -> None:
    """``timer_create(SIGEV_THREAD)`` whose notification function is libc's ``_exit`` and
    whose value is ``exit_code``: on expiry a new native thread calls ``_exit(exit_code)``,
    which needs neither the GIL nor a live interpreter. Once per process (the last teardown)."""
    libc = ctypes.CDLL(None, use_errno=True)
    rt = libc if hasattr(libc, "timer_create") else ctypes.CDLL("librt.so.1", use_errno=True)  # glibc < 2.34
    event = _Sigevent(value=int(exit_code), notify=_SIGEV_THREAD)
    event.un.thread.function = ctypes.cast(libc._exit, ctypes.c_void_p).value
    timer = ctypes.c_void_p()
    if rt.timer_create(_CLOCK_MONOTONIC, ctypes.byref(event), ctypes.byref(timer)) != 0:
        raise OSError(ctypes.get_errno(), "timer_create for the exit backstop failed")
    whole = int(seconds)
    when = _Itimerspec(it_value=_Timespec(whole, int((seconds - whole) * 1e9)))
    if rt.timer_settime(timer, 0, ctypes.byref(when), None) != 0:
        raise OSError(ctypes.get_errno(), "timer_settime for the exit backstop failed")


def exit_process(code: int) -> NoReturn:
    """End a node process whose work and ROS shutdown are done, without the interpreter's
    finalization: Fast DDS's static destructors have hung processes at exit
    (eProsima/Fast-DDS#1921). Everything a node writes is written and closed by then (stats,
    bag); stdout and stderr are flushed here."""
    _flush_std_streams()
    os._exit(code)


def _flush_std_streams() -> None:
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # closed or broken pipe: nothing left to lose
            pass


def enable_stack_dumps() -> None:
    """SIGUSR1 prints every thread's Python stack to stderr: a node that does not stop can be
    asked where it is (the tests' NodeProc does so before giving up on one)."""
    faulthandler.register(signal.SIGUSR1, all_threads=True)
