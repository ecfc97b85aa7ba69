"""MCAP ``ros2msg`` schema text for the dfc_msgs types, generated from the ``.msg`` files.

The ``.msg`` files are the one source of truth for the wire format. A ROS 2 MCAP schema is the
root definition followed, for every nested type it uses (transitively, each once), by a line
of 80 ``=``, a line ``MSG: pkg/Type`` and that type's definition; readers (rosbags, mcap_ros2)
fail on nested types otherwise.

Where the ``.msg`` files are looked up, first match wins:

1. ``<sys.prefix>/share/<pkg>/msg`` -- what the interface build installed into the venv, i.e.
   exactly the definitions whose CDR crosses DDS;
2. the checkout's ``msg_schemas/msg`` (for ``dfc_msgs`` only; offline tools in a checkout
   whose interface package is not built);
3. a built-in copy of the two standard dependencies (Header, Time), which never change.

No rclpy import here: offline tools (data collection, ``dfc bag info``) must work without ROS.
"""

from __future__ import annotations

import hashlib
import re
import sys
import warnings
from functools import cache
from pathlib import Path

PACKAGE: str = "dfc_msgs"
SEPARATOR: str = "=" * 80

# Repo layout: dfc_ros/bag/schema.py -> <repo>/msg_schemas/msg
REPO_MSG_DIR: Path = Path(__file__).resolve().parents[2] / "msg_schemas" / "msg"

_PRIMITIVES: frozenset[str] = frozenset(
    {
        "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
        "int32", "uint32", "int64", "uint64", "string", "wstring",
    }
)

# The standard dependencies, verbatim from ROS 2 Jazzy (std_msgs 5.3, builtin_interfaces
# 2.0), used only when the venv has no share/ copy (a bag tool run outside the ROS venv).
_BUILTIN_DEFS: dict[str, str] = {
    "std_msgs/msg/Header": (
        "# Standard metadata for higher-level stamped data types.\n"
        "# This is generally used to communicate timestamped data\n"
        "# in a particular coordinate frame.\n"
        "\n"
        "# Two-integer timestamp that is expressed as seconds and nanoseconds.\n"
        "builtin_interfaces/Time stamp\n"
        "\n"
        "# Transform frame with which this data is associated.\n"
        "string frame_id\n"
    ),
    "builtin_interfaces/msg/Time": (
        "# This message communicates ROS Time defined here:\n"
        "# https://design.ros2.org/articles/clock_and_time.html\n"
        "\n"
        "# The seconds component, valid over all int32 values.\n"
        "int32 sec\n"
        "\n"
        "# The nanoseconds component, valid in the range [0, 1e9), to be added to the seconds"
        " component. \n"
        "# e.g.\n"
        "# The time -1.7 seconds is represented as {sec: -2, nanosec: 3e8}\n"
        "# The time 1.7 seconds is represented as {sec: 1, nanosec: 7e8}\n"
        "uint32 nanosec\n"
    ),
}


class SchemaError(LookupError):
    """A message definition that cannot be found or parsed."""


def normalize_type(name: str, package: str | None = None) -> str:
    """``pkg/Type``, ``pkg/msg/Type`` or bare ``Type`` (inside ``package``) -> ``pkg/msg/Type``."""
    parts = name.strip().split("/")
    if len(parts) == 3 and parts[1] == "msg":
        return name.strip()
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    if len(parts) == 1 and package:
        return f"{package}/msg/{parts[0]}"
    raise SchemaError(f"cannot interpret message type name {name!r}")


def short_type(name: str) -> str:
    """``pkg/msg/Type`` -> ``pkg/Type`` (the spelling of MCAP ``MSG:`` lines)."""
    pkg, _, typ = normalize_type(name).split("/")
    return f"{pkg}/{typ}"


def installed_msg_dir(package: str = PACKAGE) -> Path:
    """Where the interface build installed ``package``'s ``.msg`` files in this venv."""
    return Path(sys.prefix) / "share" / package / "msg"


def _candidate_files(type_name: str) -> list[Path]:
    pkg, _, typ = normalize_type(type_name).split("/")
    files = [installed_msg_dir(pkg) / f"{typ}.msg"]
    if pkg == PACKAGE:
        files.append(REPO_MSG_DIR / f"{typ}.msg")
    return files


@cache
def message_text(type_name: str) -> str:
    """The verbatim ``.msg`` text of one type (no dependencies)."""
    full = normalize_type(type_name)
    for path in _candidate_files(full):
        if path.is_file():
            return path.read_text(encoding="utf-8")
    if full in _BUILTIN_DEFS:
        return _BUILTIN_DEFS[full]
    looked = [str(p) for p in _candidate_files(full)]
    raise SchemaError(f"no .msg file for {full} (looked in {looked})")


def field_types(text: str, package: str) -> list[str]:
    """The non-primitive field types used by a ``.msg`` text, normalized, in order."""
    found: list[str] = []
    for raw_line in text.splitlines():
        line = raw_line.split("#", 1)[0].strip()
        if not line:
            continue
        tokens = line.split()
        if len(tokens) < 2 or "=" in tokens[1]:  # constants ("int8 FOO=1") carry primitives
            continue
        base = re.sub(r"\[.*\]$", "", tokens[0])  # strip array suffix: [] / [N] / [<=N]
        base = re.sub(r"<=\d+$", "", base)  # bounded strings: string<=N
        if base in _PRIMITIVES:
            continue
        if base == "Header":  # ROS 1 spelling that some tools still accept
            base = "std_msgs/Header"
        found.append(normalize_type(base, package))
    return found


def dependencies(type_name: str) -> list[str]:
    """All nested types of ``type_name``, depth first, each once (rosbag2's order)."""
    order: list[str] = []
    seen: set[str] = {normalize_type(type_name)}

    def visit(name: str) -> None:
        pkg = name.split("/")[0]
        for dep in field_types(message_text(name), pkg):
            if dep not in seen:
                seen.add(dep)
                order.append(dep)
                visit(dep)

    visit(normalize_type(type_name))
    return order


@cache
def schema_text(type_name: str) -> str:
    """The full concatenated ros2msg definition of ``type_name`` (root first)."""
    root = normalize_type(type_name)
    parts = [message_text(root).rstrip("\n")]
    for dep in dependencies(root):
        parts.append(f"{SEPARATOR}\nMSG: {short_type(dep)}\n{message_text(dep).rstrip(chr(10))}")
    return "\n".join(parts) + "\n"


def dfc_types() -> list[str]:
    """The dfc_msgs message types, from the installed package or the checkout."""
    for directory in (installed_msg_dir(PACKAGE), REPO_MSG_DIR):
        if directory.is_dir():
            names = sorted(p.stem for p in directory.glob("*.msg"))
            if names:
                return [f"{PACKAGE}/msg/{n}" for n in names]
    raise SchemaError("no dfc_msgs .msg files found (run launch_scripts/setup.sh)")


def all_schemas() -> dict[str, str]:
    """``{"dfc_msgs/msg/Features": full schema text, ...}`` for every dfc_msgs type."""
    return {name: schema_text(name) for name in dfc_types()}


def msg_files_hash(directory: Path = REPO_MSG_DIR) -> str:
    """sha256 over the ``.msg`` files of a directory (names and contents), for stale checks."""
    digest = hashlib.sha256()
    for path in sorted(directory.glob("*.msg")):
        digest.update(path.name.encode())
        digest.update(b"\0")
        digest.update(path.read_bytes())
        digest.update(b"\0")
    return digest.hexdigest()


def check_installed_matches_repo() -> bool:
    """Warn (and return False) if the built interface package is older than the checkout's."""
    inst = installed_msg_dir(PACKAGE)
    if not (inst.is_dir() and REPO_MSG_DIR.is_dir()):
        return True
    if msg_files_hash(inst) == msg_files_hash(REPO_MSG_DIR):
        return True
    warnings.warn(
        "installed dfc_msgs differs from msg_schemas/msg: rerun launch_scripts/setup.sh",
        stacklevel=2,
    )
    return False
