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


def save(model: nn.Module, path: Path, config: Any, metrics: dict | None = None, **extra: Any) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    tmp = path.with_suffix(".safetensors.tmp")
    save_file(state, str(tmp))
    tmp.replace(path.with_suffix(".safetensors"))
    meta = {
        "config": dataclasses.asdict(config) if dataclasses.is_dataclass(config) else config,
        "command": _command_line(),
        "metrics": metrics or {},
        **extra,
    }
    path.with_suffix(".json").write_text(json.dumps(meta, indent=2, default=float) + "\n")


def _command_line() -> str:
    prog = Path(sys.argv[0]).name
    if prog in ("dfc", "cli.py"):
        return " ".join(["dfc", *sys.argv[1:]])
    return " ".join(sys.argv)


def load(model: nn.Module, path: Path) -> dict:
    """Load weights into ``model``; returns the JSON metadata (``{}`` if there is none)."""
    path = Path(path).with_suffix(".safetensors")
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
    meta_path = path.with_suffix(".json")
    return json.loads(meta_path.read_text()) if meta_path.is_file() else {}


def load_meta(path: Path) -> dict:
    meta_path = Path(path).with_suffix(".json")
    return json.loads(meta_path.read_text()) if meta_path.is_file() else {}


def update_metrics(path: Path, metrics: dict) -> None:
    meta_path = Path(path).with_suffix(".json")
    meta = load_meta(path)
    meta.setdefault("metrics", {}).update(metrics)
    meta_path.write_text(json.dumps(meta, indent=2, default=float) + "\n")


def set_threads(n: int | None) -> None:
    if n:
        torch.set_num_threads(n)
