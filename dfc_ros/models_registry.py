"""Where the model checkpoints live, what they are called, and which of them exist.

Every model file name is built here (a checkpoint is ``NAME.safetensors`` + ``NAME.json``;
paths are given without the suffix):

- VQ-VAE: ``vqvae``; Level B estimator: ``estimator``
- robot: ``robot_<variant>``; a paper robot of another codebook than 6 bits
  ``robot_paper<v>bit``; the dynamic-JPEG robot ``robot_jpeg_dynamic`` (``robot_name``)
- observer: ``observer_<level>_beta<beta:g>_<robot>[_replica][_distortion][_estimate]``
  (``observer_name``); ``observer_<level>_beta<beta:g>`` is accepted too (``observer_path``)
- estimator adapted to a sender: ``estimator_for_<observer name>`` or
  ``estimator_for_static<v>`` (``adapted_estimator_name``)
- neural image codec: ``neural_codec_lmbda<lambda:g>`` (``neural_codec_name``)

Nothing here loads a model; the trainers, the pipeline, the CLI and the nodes resolve names
and default paths here so that one place decides what "the shipped model" means.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from dfc_ros import checkpoint
from dfc_ros.checkpoint import MODELS_DIR, CheckpointError

ROBOT_VARIANTS: tuple[str, ...] = ("paper", "robust")  # the VQ link's robots, the ones the nodes run
LEVELS: tuple[str, ...] = ("A", "B", "C")
FULL_BITS = 6  # the largest codebook (codec/vqvae.py: MAX_BITS): a paper robot's default
VQVAE = "vqvae"
ESTIMATOR = "estimator"


def robot_name(variant: str, paper_bits: int = FULL_BITS, image_schedule: str = "episode") -> str:
    """``robot_<variant>``; a paper robot of another codebook than 6 bits ``robot_paper<v>bit``;
    the dynamic-JPEG robot (``jpeg`` with ``image_schedule="step"``) ``robot_jpeg_dynamic``."""
    suffix = f"{paper_bits}bit" if variant == "paper" and paper_bits != FULL_BITS else ""
    if variant == "jpeg" and image_schedule == "step":
        suffix = "_dynamic"
    return f"robot_{variant}{suffix}"


def observer_name(level: str, beta: float, robot: str = "robust", replica: bool = False, distortion: bool = False,
                  estimate: bool = False) -> str:
    """``observer_<level>_beta<beta:g>_<robot>`` with ``_replica``, ``_distortion``, ``_estimate``
    for the observers with those inputs (agents/observer.py)."""
    suffix = ("_replica" if replica else "") + ("_distortion" if distortion else "") + ("_estimate" if estimate else "")
    return f"observer_{level}_beta{float(beta):g}_{robot}{suffix}"


def adapted_estimator_name(observer: str | Path = "", static_bits: int = -1) -> str:
    """The general estimator fine-tuned on a sender's traffic: ``estimator_for_<observer file
    name>`` or, without an observer, ``estimator_for_static<static_bits>``."""
    return f"{ESTIMATOR}_for_{Path(observer).name if observer else f'static{static_bits}'}"


def neural_codec_name(lmbda: float) -> str:
    return f"neural_codec_lmbda{lmbda:g}"


def model_path(name: str, models_dir: str | Path = MODELS_DIR) -> Path:
    """The checkpoint path (no suffix) of the model ``name`` in ``models_dir``."""
    return Path(models_dir) / name


def weights_file(path: str | Path) -> Path:
    """The ``.safetensors`` file of a checkpoint path given with or without its suffix."""
    return checkpoint.weights_path(path)


def exists(path: str | Path) -> bool:
    """Whether the checkpoint's weights file is there."""
    return checkpoint.exists(path)


def vqvae_path(models_dir: Path = MODELS_DIR) -> Path:
    """Default VQ-VAE checkpoint."""
    return model_path(VQVAE, models_dir)


def estimator_path(models_dir: Path = MODELS_DIR) -> Path:
    """Default (general) Level B estimator checkpoint."""
    return model_path(ESTIMATOR, models_dir)


def robot_path(variant: str = "robust", models_dir: Path = MODELS_DIR) -> Path:
    """Default robot checkpoint of a variant."""
    if variant not in ROBOT_VARIANTS:
        raise ValueError(f"robot variant must be one of {ROBOT_VARIANTS}, got {variant!r}")
    return model_path(robot_name(variant), models_dir)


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
    with_robot = model_path(observer_name(level, beta, robot, replica, distortion, estimate), models_dir)
    if replica or distortion or estimate:
        return with_robot
    plain = Path(models_dir) / f"observer_{level}_beta{float(beta):g}"
    if not exists(with_robot) and exists(plain):
        return plain
    return with_robot


def plain_observers(level: str, robot: str, models_dir: Path = MODELS_DIR) -> list[Path]:
    """The observers of ``level`` for ``robot`` in ``models_dir`` without side inputs (named
    ``observer_name(level, <beta>, robot)``), by name; paths without suffix."""
    found = sorted(Path(models_dir).glob(f"observer_{level}_beta*_{robot}.safetensors"))
    return [Path(models_dir) / _stem(p) for p in found]


def observers(level: str, robot: str, models_dir: Path = MODELS_DIR) -> list[Path]:
    """Every observer of ``level`` for ``robot`` in ``models_dir``, with or without side inputs
    (``observer_name(level, <beta>, robot[, ...])``), by name; paths without suffix."""
    found = sorted(Path(models_dir).glob(f"observer_{level}_beta*_{robot}.safetensors"))
    found += sorted(Path(models_dir).glob(f"observer_{level}_beta*_{robot}_*.safetensors"))
    return [Path(models_dir) / _stem(p) for p in found]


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
