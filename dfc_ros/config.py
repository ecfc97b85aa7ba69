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


def field_help(cls: type) -> dict[str, str]:
    """The help of each field of the dataclass ``cls``: its ``metadata["help"]``, else the
    comment after it in the class source (``x: int = 3  # what x is``), else the comment lines
    right above it (tyro's conventions)."""
    import inspect
    import io
    import tokenize

    after: dict[str, str] = {}
    above: dict[str, str] = {}
    try:
        source = inspect.getsource(cls)
    except (OSError, TypeError):
        source = ""
    current: str | None = None  # the field whose logical line this is
    pending: list[str] = []  # the comment lines since the last statement or blank line
    tokens = list(tokenize.generate_tokens(io.StringIO(source).readline)) if source else []
    for i, tok in enumerate(tokens):
        if tok.type == tokenize.NEWLINE:
            current, pending = None, []
        elif (tok.type == tokenize.NAME and i + 1 < len(tokens) and tokens[i + 1].string == ":"
              and tokens[i - 1].type in (tokenize.NEWLINE, tokenize.INDENT, tokenize.NL, tokenize.DEDENT)):
            current = tok.string
            if pending:
                above[current] = " ".join(pending)
        elif tok.type == tokenize.COMMENT:
            text = tok.string.lstrip("#").strip()
            if current is None:
                pending.append(text)
            elif current not in after:
                after[current] = text
        elif tok.type == tokenize.NL and tokens[i - 1].type != tokenize.COMMENT and current is None:
            pending = []  # a blank line ends a comment block
    fields = dataclasses.fields(cls)
    return {f.name: f.metadata.get("help") or after.get(f.name) or above.get(f.name, "") for f in fields}


def describe(cfg: Any, prefix: str = "") -> list[tuple[str, Any, str]]:
    """Every ``--set`` key of the config ``cfg`` (nested ones as ``ppo.lr``) with its value in
    ``cfg`` and its help (``field_help``)."""
    rows: list[tuple[str, Any, str]] = []
    helps = field_help(type(cfg))
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            rows += describe(value, f"{prefix}{f.name}.")
        else:
            rows.append((f"{prefix}{f.name}", value, helps[f.name]))
    return rows
