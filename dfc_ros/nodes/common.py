"""What every dfc node process shares: safe ROS environment defaults, init, spin, shutdown.

Import this module (or call :func:`ros_env_defaults`) before ``rclpy.init``: DDS reads the
discovery variables when the context is created, and the default discovery range sends
multicast out of the machine's real network interface.
"""

from __future__ import annotations

import inspect
import os
import signal
import threading
from collections.abc import Callable, Sequence
from types import FrameType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover - typing only
    from rclpy.context import Context
    from rclpy.executors import Executor
    from rclpy.node import Node

# Network safety: this module sets the localhost-only default at import, so any process that
# imports it before creating a ROS context is safe even if it forgets the explicit call.
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

# How often the spin loop returns to Python so that signal handlers run (rcl's wait does not
# wake on signals; see spin_until_shutdown).
_SPIN_POLL_S: float = 0.1

# Which rclpy executor the node processes spin: "single" (rclpy's SingleThreadedExecutor, the
# Python wait-set loop) or "events" (rclpy.experimental's EventsExecutor, its C++ event queue).
# ``bench/throughput.py --executors`` compares them; set DFC_EXECUTOR to choose.
EXECUTORS = ("single", "events")
DEFAULT_EXECUTOR = "single"


def make_executor(context: Context, kind: str | None = None) -> Executor:
    """A new executor of ``kind`` (default: $DFC_EXECUTOR, else ``DEFAULT_EXECUTOR``)."""
    kind = kind or os.environ.get("DFC_EXECUTOR") or DEFAULT_EXECUTOR
    if kind == "events":
        from rclpy.experimental import EventsExecutor

        return EventsExecutor(context=context)
    if kind == "single":
        from rclpy.executors import SingleThreadedExecutor

        return SingleThreadedExecutor(context=context)
    raise ValueError(f"DFC_EXECUTOR must be one of {EXECUTORS}, got {kind!r}")


class WithMessageInfo:
    """A subscription callback ``fn(msg, info)`` that both rclpy executors call correctly.

    rclpy picks "message and info" for a callback that cannot be called with one argument
    (``Subscription.callback``'s signature check); the Python executor then calls it with two
    arguments, but the ``EventsExecutor`` of rclpy 7.1 (Jazzy) passes the ``(msg, info)`` tuple
    as one, so a plain two-argument callback raises there ("SystemError: null argument to
    internal routine" from ``spin_once``). This wrapper shows rclpy a two-parameter signature and
    accepts both calls.
    """

    __signature__ = inspect.Signature([inspect.Parameter("msg", inspect.Parameter.POSITIONAL_ONLY),
                                       inspect.Parameter("info", inspect.Parameter.POSITIONAL_ONLY)])

    def __init__(self, fn: Callable[[Any, dict[str, Any]], None]) -> None:
        self.fn = fn

    def __call__(self, *args: Any) -> None:
        if len(args) == 1:  # EventsExecutor: one (msg, info) tuple
            args = tuple(args[0])
        msg, info = args
        self.fn(msg, info)


def ros_env_defaults(domain_id: int | None = None) -> dict[str, str]:
    """Set ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (unless set) and ROS_DOMAIN_ID.

    An explicit ``domain_id`` wins over the environment; without one ROS_DOMAIN_ID keeps
    whatever the environment says (DDS default 0). Returns the values in force.
    """
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if domain_id is not None:
        # 0..101: the ids whose DDS ports stay clear of Linux's ephemeral port range.
        if not 0 <= int(domain_id) <= 101:
            raise ValueError(f"ROS_DOMAIN_ID {domain_id} outside 0..101")
        os.environ["ROS_DOMAIN_ID"] = str(int(domain_id))
    return {
        "ROS_AUTOMATIC_DISCOVERY_RANGE": os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"],
        "ROS_DOMAIN_ID": os.environ.get("ROS_DOMAIN_ID", "0"),
    }


def _bootstrap_lib_dirs() -> set[str]:
    """The dirs ros-wheels-bootstrapper puts on LD_LIBRARY_PATH for this interpreter."""
    import glob
    import sys

    site = os.path.join(sys.prefix, "lib", f"python{sys.version_info[0]}.{sys.version_info[1]}",
                        "site-packages")
    dirs = {os.path.realpath(os.path.join(sys.prefix, "lib"))}
    dirs.update(os.path.realpath(p) for p in glob.glob(os.path.join(site, "ros_*.libs")))
    return dirs


def child_env(domain_id: int | None = None, base: dict[str, str] | None = None) -> dict[str, str]:
    """Environment for a child process of another (or the same) venv running a node.

    Drops the wheels bootstrapper's guard variable: it is inherited, and a child started with
    it keeps the parent's LD_LIBRARY_PATH instead of computing its own venv's.
    """
    env = dict(os.environ if base is None else base)
    if env.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None) is not None:
        # Also take out the library dirs this interpreter's bootstrapper added (its venv's
        # lib/ and site-packages/ros_*.libs): in another venv they would shadow its own.
        ours = _bootstrap_lib_dirs()
        parts = [p for p in env.get("LD_LIBRARY_PATH", "").split(os.pathsep)
                 if p and os.path.realpath(p) not in ours]
        if parts:
            env["LD_LIBRARY_PATH"] = os.pathsep.join(parts)
        else:
            env.pop("LD_LIBRARY_PATH", None)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(int(domain_id))
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def init_ros(domain_id: int | None = None, args: Sequence[str] | None = None) -> Context:
    """``rclpy.init`` with safe env defaults and *without* rclpy's own signal handlers.

    rclpy's handlers turn SIGINT into a KeyboardInterrupt wherever the code happens to be
    (stack traces from inside callbacks); :func:`spin_until_shutdown` installs plain Python
    handlers that only ask the spin loop to stop.
    """
    ros_env_defaults(domain_id)
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(args=list(args) if args is not None else None,
               signal_handler_options=SignalHandlerOptions.NO)
    from rclpy.utilities import get_default_context

    return get_default_context()


class ShutdownRequest:
    """A stop flag set by SIGINT/SIGTERM (or by code, e.g. a node that finished its work)."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self.signum: int | None = None

    def set(self, signum: int | None = None) -> None:
        """Ask the spin loop to stop; remembers the first signal number."""
        if self.signum is None and signum is not None:
            self.signum = signum
        self._event.set()

    def is_set(self) -> bool:
        """Whether a stop was requested."""
        return self._event.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until a stop is requested (or timeout); returns is_set()."""
        return self._event.wait(timeout)


def install_signal_handlers(stop: ShutdownRequest) -> dict[int, Any]:
    """Route SIGINT/SIGTERM to ``stop``; returns the previous handlers (main thread only)."""
    previous: dict[int, Any] = {}
    if threading.current_thread() is not threading.main_thread():
        return previous  # signal.signal only works in the main thread

    def _handler(signum: int, _frame: FrameType | None) -> None:
        stop.set(signum)

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, _handler)
    return previous


def restore_signal_handlers(previous: dict[int, Any]) -> None:
    """Undo :func:`install_signal_handlers`."""
    for sig, handler in previous.items():
        signal.signal(sig, handler)


def spin_until_shutdown(
    node: Node,
    stop: ShutdownRequest | None = None,
    executor: Executor | str | None = None,
    until: Callable[[], bool] | None = None,
) -> int | None:
    """Spin ``node`` until SIGINT/SIGTERM, ``stop.set()``, ``until()`` or rclpy shutdown.

    Never raises for an ordinary shutdown (KeyboardInterrupt, ExternalShutdownException,
    context already shut down). ``executor``: one to use, or the kind of a new one (see
    :func:`make_executor`). Returns the signal number that stopped it, or None. The node
    is left alive: the caller closes its resources, then calls :func:`shutdown_ros`.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException, ShutdownException

    stop = stop or ShutdownRequest()
    previous = install_signal_handlers(stop)
    own_executor = executor is None or isinstance(executor, str)  # an executor kind: ours to shut down
    if executor is None or isinstance(executor, str):
        executor = make_executor(node.context, executor)
    executor.add_node(node)
    try:
        # rcl's wait set does not wake on signals, so wait in short slices: a Python signal
        # handler then runs within _SPIN_POLL_S, while messages still wake the wait at once.
        while not stop.is_set() and rclpy.ok(context=node.context):
            executor.spin_once(timeout_sec=_SPIN_POLL_S)
            if until is not None and until():
                break
    except (KeyboardInterrupt, ExternalShutdownException):
        stop.set(signal.SIGINT)
    except ShutdownException:  # our executor was shut down from elsewhere: done
        pass
    finally:
        restore_signal_handlers(previous)
        try:
            executor.remove_node(node)
        except Exception:  # noqa: BLE001 - context may already be gone; nothing to clean
            pass
        if own_executor:
            executor.shutdown(timeout_sec=0.0)
    return stop.signum


def spin_until_idle(
    node: Node,
    progress: Callable[[], int],
    idle_s: float = 0.2,
    max_s: float = 2.0,
) -> int:
    """After a stop, take what DDS already delivered: spin until ``progress()`` (e.g. a
    received-message count) has not changed for ``idle_s``, at most ``max_s``.

    A SIGTERM can arrive while acknowledged samples still sit in the reader's queue; a
    recorder that stopped at once would lose them. Returns how much progress was made.
    """
    import time

    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    if not rclpy.ok(context=node.context):
        return 0
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    start_value = progress()
    deadline = time.monotonic() + max_s
    last_change = time.monotonic()
    last_value = start_value
    try:
        while time.monotonic() < deadline and time.monotonic() - last_change < idle_s:
            executor.spin_once(timeout_sec=min(0.05, idle_s))
            value = progress()
            if value != last_value:
                last_value = value
                last_change = time.monotonic()
    except Exception:  # noqa: BLE001 - context shut down meanwhile: nothing more to take
        pass
    finally:
        try:
            executor.remove_node(node)
        except Exception:  # noqa: BLE001
            pass
        executor.shutdown(timeout_sec=0.0)
    return last_value - start_value


def shutdown_ros(node: Node | None = None) -> None:
    """Destroy ``node`` (if any) and shut the default context down; safe to call twice."""
    import rclpy

    if node is not None:
        try:
            node.destroy_node()
        except Exception:  # noqa: BLE001 - already destroyed or context gone
            pass
    rclpy.try_shutdown()
