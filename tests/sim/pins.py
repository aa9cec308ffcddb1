"""Pinned draws of the benchmark: what fixed keys draw (scenes, episodes) is fingerprinted in
``benchmark_pins.json``, so a change to MJX-EVT's episodes cannot pass unnoticed.

Every table compares policies on episodes drawn from keys; a change to what a key draws changes them all.
Such a change is its own commit that re-measures the expert and baseline rows and rewrites the pins:

    TRACKVLA_WRITE_PINS=1 python -m pytest -n 0 -p no:cacheprovider \
        tests/sim/test_tasks.py tests/sim/test_holdout.py
"""

import hashlib
import json
import os
from pathlib import Path

import jax
import numpy as np

from trackvla_jax.train.atomic import atomic_write

PINS = Path(__file__).with_name("benchmark_pins.json")


def fingerprint(tree) -> dict:
    """Per leaf of ``tree``: integer and bool leaves by SHA-256 of their bytes (exact); float leaves by
    [sum |x|, sum x * w] in float64 with fixed weights w, so a moved value or two swapped values show, while
    the float32 rounding of another XLA build (~6e-8 of a value) stays within `differing`'s tolerance."""
    out = {}
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        x = np.asarray(leaf)
        name = jax.tree_util.keystr(path)
        if np.issubdtype(x.dtype, np.floating):
            v = x.astype(np.float64).ravel()
            w = np.cos(0.7 * np.arange(v.size)) + 1.5  # in [0.5, 2.5]: no value weighted zero
            out[name] = [float(np.abs(v).sum()), float((v * w).sum())]
        else:
            digest = hashlib.sha256(np.ascontiguousarray(x).tobytes()).hexdigest()
            out[name] = f"{x.dtype}{list(x.shape)}:{digest}"
    return out


def differing(got: dict, want: dict) -> list[str]:
    """The leaves whose fingerprints differ (or that only one side has)."""
    bad = set(got) ^ set(want)
    for leaf in set(got) & set(want):
        g, w = got[leaf], want[leaf]
        if isinstance(w, str) or isinstance(g, str):
            bad |= {leaf} if g != w else set()
        elif not np.allclose(g, w, rtol=0.0, atol=2e-7 * (1.0 + w[0])):  # ~3 roundings of every value
            bad.add(leaf)
    return sorted(bad)


def check_pinned(name: str, tree) -> None:
    """Assert that ``tree`` matches the pin ``name`` (with TRACKVLA_WRITE_PINS=1: record it instead)."""
    got = fingerprint(tree)
    pins = json.loads(PINS.read_text()) if PINS.exists() else {}
    if os.environ.get("TRACKVLA_WRITE_PINS") == "1":
        pins[name] = got
        text = json.dumps(pins, indent=1, sort_keys=True) + "\n"
        atomic_write(PINS, lambda f: f.write(text.encode()))
        return
    assert name in pins, f"no pin {name!r} in {PINS.name}; record it (module docstring of tests/sim/pins.py)"
    bad = differing(got, pins[name])
    assert not bad, f"{name}: the benchmark's draw changed in {bad} (see tests/sim/pins.py)"
