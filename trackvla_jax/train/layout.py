"""Layouts of pytrees: every leaf's key path, shape and dtype, to check a restore target against.

    stored = layout_json(describe("state", state))      # JSON: [[key path, shape, dtype name], ...]
    check_against_layout("target", describe("target", target), parse_layout(stored, where), where)

`checkpoint` stores `layout_json` as the ``layout`` item beside every saved tree, so that a target that
does not fit names the first leaf that differs instead of failing deep in orbax.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import numpy as np

__all__ = [
    "LAYOUT_FORMAT",
    "Layout",
    "Leaf",
    "check_against_layout",
    "describe",
    "layout_json",
    "parse_layout",
]

LAYOUT_FORMAT = "trackvla_jax.train.checkpoint/1"

# (key path, shape, dtype name) of one leaf.
Leaf = tuple[str, tuple[int, ...], str]
# key path -> (shape, dtype name), as read back from a stored layout.
Layout = dict[str, tuple[tuple[int, ...], str]]


def describe(name: str, tree) -> list[Leaf]:
    """Key path, shape and dtype of every leaf; rejects leaves orbax cannot store as arrays."""
    described = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        key = jax.tree_util.keystr(path) or "<root>"
        if isinstance(leaf, jax.core.Tracer):
            raise TypeError(
                f"{name}: the leaf at {key} is a traced value; save and restore outside jit/grad/vmap"
            )
        if isinstance(leaf, jax.Array | np.ndarray | np.generic | jax.ShapeDtypeStruct):
            described.append((key, tuple(int(d) for d in leaf.shape), str(leaf.dtype)))
        elif isinstance(leaf, bool | int | float | complex):
            described.append((key, (), type(leaf).__name__))
        else:
            raise TypeError(
                f"{name}: the leaf at {key} is a {type(leaf).__name__}; expected jax/numpy arrays, "
                "jax.ShapeDtypeStruct or Python numbers"
            )
    return described


def layout_json(leaves: list[Leaf]) -> dict:
    """The JSON form of ``leaves`` that `parse_layout` reads back."""
    return {"format": LAYOUT_FORMAT, "leaves": [[key, list(shape), dtype] for key, shape, dtype in leaves]}


def parse_layout(raw, where: str) -> Layout:
    """The `Layout` of a stored `layout_json` (``where`` names the checkpoint in errors)."""
    if not isinstance(raw, Mapping) or raw.get("format") != LAYOUT_FORMAT or "leaves" not in raw:
        raise ValueError(f"{where}: the layout item was not written by trackvla_jax.train.checkpoint")
    return {key: (tuple(shape), dtype) for key, shape, dtype in raw["leaves"]}


def check_against_layout(name: str, target: list[Leaf], saved: Layout, where: str) -> None:
    """Raise on the first leaf where `target` and the stored layout disagree in key path or shape."""
    seen = set()
    for key, shape, _ in target:
        if key not in saved:
            preview = ", ".join(list(saved)[:3]) or "nothing"
            raise ValueError(
                f"{name}: the target has a leaf at {key} that the checkpoint {where} does not hold "
                f"(its first leaves: {preview})"
            )
        stored_shape = saved[key][0]
        if stored_shape != shape:
            raise ValueError(
                f"{name}: the leaf at {key} has shape {shape} in the target but {stored_shape} in the "
                f"checkpoint {where}"
            )
        seen.add(key)
    extra = [key for key in saved if key not in seen]
    if extra:
        more = f" (and {len(extra) - 1} more)" if len(extra) > 1 else ""
        raise ValueError(
            f"{name}: the checkpoint {where} holds a leaf at {extra[0]}{more} that the target lacks"
        )
