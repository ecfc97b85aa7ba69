"""Checkpoints: safetensors weights with their config and metrics as JSON beside them.

``NAME.safetensors`` holds the tensors (never a pickle), ``NAME.json`` the config that
produced them, the command line, and the evaluation metrics.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

MODELS_DIR = Path(__file__).resolve().parent / "models"


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, truncated or does not fit the model."""


def _stem(path: Path | str) -> str:
    s = str(path)
    for ext in (".safetensors", ".json"):
        if s.endswith(ext):
            return s[: -len(ext)]
    return s


def weights_path(path: Path | str) -> Path:
    """``NAME.safetensors`` for a checkpoint named ``NAME`` (with or without the suffix).

    Not ``Path.with_suffix``: it would cut a dotted name ("observer_C_beta0.1" -> "..._beta0").
    """
    return Path(_stem(path) + ".safetensors")


def meta_path(path: Path | str) -> Path:
    return Path(_stem(path) + ".json")


def exists(path: Path | str) -> bool:
    return weights_path(path).is_file()


def save(model: nn.Module, path: Path, config: Any, metrics: dict | None = None, **extra: Any) -> None:
    path = weights_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    tmp = Path(str(path) + ".tmp")
    save_file(state, str(tmp))
    tmp.replace(path)
    meta = {
        "config": (dataclasses.asdict(config) if dataclasses.is_dataclass(config) and not isinstance(config, type)
                   else config),
        "command": _command_line(),
        "metrics": metrics or {},
        **extra,
    }
    meta_path(path).write_text(json.dumps(meta, indent=2, default=float) + "\n")


def _command_line() -> str:
    prog = Path(sys.argv[0]).name
    if prog in ("dfc", "cli.py"):
        return " ".join(["dfc", *sys.argv[1:]])
    return " ".join(sys.argv)


def load(model: nn.Module, path: Path) -> dict:
    """Load weights into ``model``; returns the JSON metadata (``{}`` if there is none)."""
    path = weights_path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        state = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"not a valid safetensors checkpoint: {path} ({e})") from None
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        first = str(e).strip().splitlines()[0]
        raise CheckpointError(f"checkpoint {path} does not fit {type(model).__name__}: {first}") from None
    return load_meta(path)


def load_meta(path: Path) -> dict:
    m = meta_path(path)
    if not m.is_file():
        return {}
    try:
        meta = json.loads(m.read_text())
    except (OSError, ValueError) as e:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
        raise CheckpointError(f"checkpoint metadata {m} is not valid JSON ({e})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("config", {}), dict):
        raise CheckpointError(f"checkpoint metadata {m} is not a JSON object with a config object")
    return meta


def verify(path: Path | str) -> None:
    """Cheap check that a checkpoint is readable, without building a model: the weights file
    has a valid safetensors header covering the file (a pickle or a truncated file fails
    here; nothing is ever unpickled) and the metadata, if any, is a JSON object."""
    from safetensors import safe_open

    w = weights_path(path)
    if not w.is_file():
        raise CheckpointError(f"checkpoint not found: {w}")
    try:
        with safe_open(str(w), framework="pt") as f:
            f.keys()
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"not a valid safetensors checkpoint: {w} ({e})") from None
    load_meta(w)


def update_metrics(path: Path, metrics: dict) -> None:
    meta = load_meta(path)
    meta.setdefault("metrics", {}).update(metrics)
    meta_path(path).write_text(json.dumps(meta, indent=2, default=float) + "\n")


def set_threads(n: int | None) -> None:
    if n:
        torch.set_num_threads(n)
