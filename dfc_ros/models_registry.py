"""Where the shipped model checkpoints live, and which of them exist.

Names under ``checkpoint.MODELS_DIR`` (paths without suffix; a checkpoint is
``NAME.safetensors`` + ``NAME.json``):

- VQ-VAE: ``vqvae``
- robot: ``robot_<variant>`` (variant ``paper`` or ``robust``)
- observer: ``observer_<level>_beta<beta:g>_<robot>`` (the training default,
  ``dfc_ros.train.observer.default_path``); ``observer_<level>_beta<beta:g>`` is accepted too.

Nothing here loads a model; the nodes and the CLI resolve default paths here so that one
place decides what "the shipped model" means.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from dfc_ros import checkpoint
from dfc_ros.checkpoint import MODELS_DIR, CheckpointError

ROBOT_VARIANTS: tuple[str, ...] = ("paper", "robust")
LEVELS: tuple[str, ...] = ("A", "B", "C")


def weights_file(path: str | Path) -> Path:
    """The ``.safetensors`` file of a checkpoint path given with or without its suffix."""
    return checkpoint.weights_path(path)


def exists(path: str | Path) -> bool:
    """Whether the checkpoint's weights file is there."""
    return checkpoint.exists(path)


def vqvae_path(models_dir: Path = MODELS_DIR) -> Path:
    """Default VQ-VAE checkpoint."""
    return Path(models_dir) / "vqvae"


def robot_path(variant: str = "robust", models_dir: Path = MODELS_DIR) -> Path:
    """Default robot checkpoint of a variant."""
    if variant not in ROBOT_VARIANTS:
        raise ValueError(f"robot variant must be one of {ROBOT_VARIANTS}, got {variant!r}")
    return Path(models_dir) / f"robot_{variant}"


def observer_path(level: str, beta: float, robot: str = "robust", models_dir: Path = MODELS_DIR,
                  replica: bool = False, distortion: bool = False, estimate: bool = False) -> Path:
    """Default observer checkpoint for (level, beta, robot variant).

    Prefers ``observer_<level>_beta<beta:g>_<robot>``; falls back to the name without the
    robot variant when only that one exists. Returns the preferred name when neither does.
    ``replica``: the observer trained with a robot replica, ``..._<robot>_replica``;
    ``distortion``: the one trained with distortion inputs, ``..._<robot>_distortion``;
    ``estimate`` (with ``replica``): the one with estimate inputs, ``..._<robot>_replica_estimate``.
    """
    if level not in LEVELS:
        raise ValueError(f"observer level must be one of {LEVELS}, got {level!r}")
    with_robot = Path(models_dir) / f"observer_{level}_beta{float(beta):g}_{robot}"
    if replica or distortion or estimate:
        return with_robot.with_name(with_robot.name + ("_replica" if replica else "") + ("_distortion" if distortion else "")
                                    + ("_estimate" if estimate else ""))
    plain = Path(models_dir) / f"observer_{level}_beta{float(beta):g}"
    if not exists(with_robot) and exists(plain):
        return plain
    return with_robot


def require(path: str | Path, what: str) -> Path:
    """``path`` if its checkpoint exists, else a ``CheckpointError`` saying what is missing."""
    if not exists(path):
        raise CheckpointError(
            f"{what} checkpoint not found: {weights_file(path)} "
            "(train it first, or pass a model path)"
        )
    return Path(path)


_OBSERVER_RE = re.compile(r"^observer_([ABC])_beta([0-9.eE+-]+?)(?:_(paper|robust))?$")


def _stem(weights: Path) -> str:
    return weights.name[: -len(".safetensors")]


def available(models_dir: Path = MODELS_DIR) -> dict[str, Any]:
    """What is shipped: ``{"vqvae": path|None, "robots": {variant: path},
    "observers": [{"level", "beta", "robot", "path"}]}`` (paths as strings, no suffix)."""
    d = Path(models_dir)
    out: dict[str, Any] = {"vqvae": None, "robots": {}, "observers": []}
    if not d.is_dir():
        return out
    if exists(vqvae_path(d)):
        out["vqvae"] = str(vqvae_path(d))
    for variant in ROBOT_VARIANTS:
        if exists(robot_path(variant, d)):
            out["robots"][variant] = str(robot_path(variant, d))
    for f in sorted(d.glob("observer_*.safetensors")):
        m = _OBSERVER_RE.match(_stem(f))
        if not m:
            continue
        try:
            beta = float(m.group(2))
        except ValueError:
            continue
        out["observers"].append(
            {"level": m.group(1), "beta": beta, "robot": m.group(3) or "robust", "path": str(d / _stem(f))}
        )
    return out
