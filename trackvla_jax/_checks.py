"""Argument checks shared by the public functions.

Shape and rank checks are static under `jit` and always run. Value checks (finiteness, ranges) can only
run on concrete arrays; on tracers they are skipped and the caller documents what happens instead.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import jax
import numpy as np


def is_concrete(x) -> bool:
    """True when `x` holds actual values (not an abstract tracer inside jit/vmap/grad)."""
    leaves = jax.tree_util.tree_leaves(x)
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in leaves)


def shape_of(x) -> tuple[int, ...]:
    return tuple(np.shape(x))


def check_rank(name: str, x, rank: int | Sequence[int], what: str) -> None:
    ranks = (rank,) if isinstance(rank, int) else tuple(rank)
    if np.ndim(x) not in ranks:
        want = " or ".join(str(r) for r in ranks)
        raise ValueError(f"{name}: expected rank {want} ({what}), got shape {shape_of(x)}")


def check_shape(name: str, x, shape: tuple[int, ...], what: str) -> None:
    """Raise unless ``x`` is given and has exactly ``shape`` (None counts as missing)."""
    if x is None or shape_of(x) != tuple(shape):
        got = None if x is None else shape_of(x)
        raise ValueError(f"{name}: expected shape {tuple(shape)} ({what}), got {got}")


def check_min_rank(name: str, x, rank: int, what: str) -> None:
    if np.ndim(x) < rank:
        raise ValueError(f"{name}: expected at least rank {rank} ({what}), got shape {shape_of(x)}")


def check_axis(name: str, x, axis: int, size: int, what: str) -> None:
    if np.ndim(x) == 0 or np.shape(x)[axis] != size:
        raise ValueError(f"{name}: expected axis {axis} of size {size} ({what}), got shape {shape_of(x)}")


def check_finite(name: str, x) -> None:
    """Raise if a concrete `x` holds NaN or inf; no-op on tracers."""
    if is_concrete(x):
        arr = np.asarray(x)
        if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
            bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
            raise ValueError(
                f"{name}: expected finite values, got {bad} non-finite entr{'y' if bad == 1 else 'ies'}"
            )


def check_positive_int(name: str, value, *, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise TypeError(f"{name}: expected an int >= {minimum}, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name}: expected an int >= {minimum}, got {value}")
    return int(value)


_FIELD_TYPES = {"int": (int, np.integer), "float": (int, float, np.integer, np.floating), "bool": (bool,)}


def check_field_types(cfg) -> None:
    """Every ``int``/``float``/``bool``/``str`` field of the dataclass ``cfg`` holds that type (a
    ``config.json`` value of the wrong type is named here, not met later as a formatting error); sizes
    (int fields) are >= 1 except ``num_register_tokens`` (checked by its config)."""
    for f in dataclasses.fields(cfg):
        value, kind = getattr(cfg, f.name), str(f.type)
        name = f"{type(cfg).__name__}.{f.name}"
        if kind == "str" and not isinstance(value, str):
            raise TypeError(f"{name}: expected a string, got {value!r}")
        if kind in _FIELD_TYPES and (
            not isinstance(value, _FIELD_TYPES[kind]) or (kind != "bool" and isinstance(value, bool))
        ):
            raise TypeError(f"{name}: expected {'an' if kind == 'int' else 'a'} {kind}, got {value!r}")
        if kind == "int" and f.name != "num_register_tokens" and value < 1:
            raise ValueError(f"{name}: expected an int >= 1, got {value}")
        if kind == "float" and not math.isfinite(value):
            raise ValueError(f"{name}: expected a finite number, got {value}")
