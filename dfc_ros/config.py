"""``--set key=value`` overrides for the typed training/eval configs (nested: ``ppo.lr=1e-4``)."""

from __future__ import annotations

import dataclasses
from typing import Any


class ConfigError(ValueError):
    pass


def _convert(value: str, current: Any) -> Any:
    if isinstance(current, bool):
        if value.lower() in ("1", "true", "yes", "on"):
            return True
        if value.lower() in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"expected a boolean, got {value!r}")
    try:
        return type(current)(value)
    except (TypeError, ValueError):
        raise ConfigError(f"expected {type(current).__name__}, got {value!r}") from None


def apply_overrides(cfg: Any, sets: list[str] | None) -> Any:
    for item in sets or []:
        if "=" not in item:
            raise ConfigError(f"--set needs key=value, got {item!r}")
        key, value = item.split("=", 1)
        target = cfg
        *parents, name = key.split(".")
        for p in parents:
            if not dataclasses.is_dataclass(target) or not hasattr(target, p):
                raise ConfigError(f"unknown config key {key!r}")
            target = getattr(target, p)
        names = {f.name for f in dataclasses.fields(target)}
        if name not in names:
            raise ConfigError(f"unknown config key {key!r} (known: {', '.join(sorted(names))})")
        setattr(target, name, _convert(value, getattr(target, name)))
    return cfg
