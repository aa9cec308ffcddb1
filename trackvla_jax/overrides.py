"""Dotted ``key=value`` overrides of nested frozen dataclasses (``--set train.steps=400``).

`override` parses a value (int, float, bool, None, tuple, string) against the type of the field it
replaces and names the field when the path or the value is wrong.
"""

from __future__ import annotations

import ast
import dataclasses
from typing import Any

import jax.numpy as jnp

__all__ = ["override"]


def _parse(path: str, text: str, current: Any) -> Any:
    if text.lower() in ("true", "false"):
        value: Any = text.lower() == "true"
    elif text.lower() == "none":
        value = None
    else:
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = text
    if isinstance(current, bool) and not isinstance(value, bool):
        raise ValueError(f"{path}: expected true or false, got {text!r}")
    if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if isinstance(current, int) and not isinstance(current, bool) and isinstance(value, float):
        raise ValueError(f"{path}: expected an int, got {text!r}")
    if (
        current is not None
        and not isinstance(value, type(current))
        and not (isinstance(current, jnp.dtype) and isinstance(value, str))
    ):
        kind = type(current).__name__
        raise ValueError(f"{path}: expected {'an' if kind[0] in 'aeiou' else 'a'} {kind}, got {text!r}")
    return value


def override(cfg, item: str):
    """``cfg`` with one ``a.b.c=value`` applied (a new frozen dataclass; ``cfg`` is untouched)."""
    if "=" not in item:
        raise ValueError(f"override {item!r}: expected KEY=VALUE (as in --set train.steps=400)")
    path, text = item.split("=", 1)
    keys = path.strip().split(".")

    def apply(obj, i):
        key = keys[i]
        names = {f.name for f in dataclasses.fields(obj)} if dataclasses.is_dataclass(obj) else set()
        if key not in names:
            where = ".".join(keys[:i]) or "the config"
            raise ValueError(f"override {path!r}: {where} has no field {key!r} (fields: {sorted(names)})")
        current = getattr(obj, key)
        if i == len(keys) - 1:
            if dataclasses.is_dataclass(current):
                raise ValueError(f"override {path!r}: is a group of settings; set one of its fields")
            return dataclasses.replace(obj, **{key: _parse(path, text.strip(), current)})
        return dataclasses.replace(obj, **{key: apply(current, i + 1)})

    return apply(cfg, 0)
