"""Layouts of pytrees: every leaf's key path, shape and dtype, to check a restore target against, and
a checksum of every array leaf, to tell a damaged checkpoint from a good one.

    stored = layout_json(describe("state", state), digests(state))   # JSON: leaves [[path, shape, dtype]]
    check_against_layout("target", describe("target", target), parse_layout(stored, where), where)
    check_digests(restored, stored, where)                            # after reading the arrays back

`checkpoint` stores `layout_json` as the ``layout`` item beside every saved tree, so that a target that
does not fit names the first leaf that differs instead of failing deep in orbax, and bytes changed on
disk are noticed instead of restored.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "LAYOUT_FORMAT",
    "Layout",
    "Leaf",
    "check_against_layout",
    "check_digests",
    "describe",
    "digests",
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


def layout_json(leaves: list[Leaf], sums: dict[str, int] | None = None) -> dict:
    """The JSON form of ``leaves`` (and their `digests`) that `parse_layout` / `check_digests` read."""
    out = {"format": LAYOUT_FORMAT, "leaves": [[key, list(shape), dtype] for key, shape, dtype in leaves]}
    if sums is not None:
        out["digests"] = sums
    return out


def _digest(x: jax.Array) -> jax.Array:
    """uint32 []: the leaf's bytes as unsigned words, each times an odd multiplier of its index, summed
    mod 2^32 (any change of a word, or of where it is, moves the sum; computed where the array lives)."""
    x = jnp.asarray(x)
    if x.dtype == jnp.bool_:
        x = x.astype(jnp.uint8)
    if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
        x = jax.random.key_data(x)
    width = {1: jnp.uint8, 2: jnp.uint16, 4: jnp.uint32}.get(x.dtype.itemsize)
    if width is None:  # 8-byte words: their two halves
        x, width = jax.lax.bitcast_convert_type(x, jnp.uint32), jnp.uint32
    words = jax.lax.bitcast_convert_type(x, width).astype(jnp.uint32).ravel()
    weights = jnp.arange(words.size, dtype=jnp.uint32) * jnp.uint32(2654435761) + jnp.uint32(1)
    return jnp.sum(words * weights, dtype=jnp.uint32)


def _array_leaves(tree) -> dict:
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(p) or "<root>": v for p, v in flat if isinstance(v, jax.Array | np.ndarray)}


def _sums(keyed: dict) -> dict[str, int]:
    return {k: int(v) for k, v in jax.device_get({k: _digest(v) for k, v in keyed.items()}).items()}


def digests(tree) -> dict[str, int]:
    """Key path -> `_digest` of every array leaf of ``tree`` (one transfer of the sums)."""
    return _sums(_array_leaves(tree))


def check_digests(tree, raw, where: str) -> None:
    """Raise ValueError naming the first leaf of a restored ``tree`` whose bytes differ from those saved
    (leaves restored at their saved dtype; a layout without digests checks nothing)."""
    saved = raw.get("digests") if isinstance(raw, Mapping) else None
    if not saved:
        return
    dtypes = {key: dtype for key, _, dtype in raw["leaves"]}
    keyed = {k: v for k, v in _array_leaves(tree).items() if k in saved and str(v.dtype) == dtypes.get(k)}
    for key, value in _sums(keyed).items():
        if value != saved[key]:
            raise ValueError(f"{where}: the stored bytes of {key} do not match their checksum (damaged)")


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
