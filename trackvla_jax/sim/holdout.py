"""The zero-shot partition of MJX-EVT's human appearances (docs/design.md section 7).

An appearance is *held out* when its outfit (shirt colour, pants colour) is one of the 11 combinations of
`HELD_OUT_OUTFITS` (one per shirt colour, every colour word still seen in other outfits), or its height
lies in the extreme 2 cm of its class (`HELD_OUT_TALL`, `HELD_OUT_SHORT`). `TaskConfig.appearances`:

  ``"all"``     the benchmark as specified: every appearance may be drawn (the default);
  ``"seen"``    nobody in the episode, target or not, active or not, wears a held-out appearance (what
                training draws, ``data.appearances``);
  ``"unseen"``  the target wears a held-out outfit at a held-out height (the zero-shot protocol).

The split rules (STT: the others differ in shirt and pants; DT/AT: a look-alike differs in exactly one
attribute) hold in every mode: `allowed_pants` / `allowed_shirt` move a colour to the next one in its
palette that keeps both the rule and the partition.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from trackvla_jax.sim import humans as hu
from trackvla_jax.tokenizer import COLOR_NAMES

__all__ = [
    "APPEARANCE_MODES",
    "HELD_OUT_OUTFITS",
    "HELD_OUT_SHORT",
    "HELD_OUT_TALL",
    "SEEN_SHORT",
    "SEEN_TALL",
    "allowed_pants",
    "allowed_shirt",
    "held_out",
    "held_out_pants",
]

APPEARANCE_MODES = ("all", "seen", "unseen")
_N = len(COLOR_NAMES)
# HELD_OUT_OUTFITS[shirt colour, pants colour]: shirt s gives up pants PANTS_COLORS[(5 s + 2) mod 6]
_HELD = np.zeros((_N, _N), bool)
for _s in range(_N):
    _HELD[hu.SHIRT_COLORS[_s], hu.PANTS_COLORS[(5 * _s + 2) % len(hu.PANTS_COLORS)]] = True
HELD_OUT_OUTFITS = _HELD
HELD_OUT_TALL = (hu.TALL_HEIGHT[1] - 0.02, hu.TALL_HEIGHT[1])  # metres: the tallest 2 cm
HELD_OUT_SHORT = (hu.SHORT_HEIGHT[0], hu.SHORT_HEIGHT[0] + 0.02)  # the shortest 2 cm
# seen heights keep 5 mm from the held-out bands; `held_out` splits the gap in the middle
SEEN_TALL = (hu.TALL_HEIGHT[0], HELD_OUT_TALL[0] - 0.005)
SEEN_SHORT = (HELD_OUT_SHORT[1] + 0.005, hu.SHORT_HEIGHT[1])


def held_out(app: hu.Appearance) -> jax.Array:
    """bool [H]: whose outfit or height is held out."""
    outfit = jnp.asarray(HELD_OUT_OUTFITS)[app.shirt, app.pants]
    tall = app.tall & (app.height > HELD_OUT_TALL[0] - 0.0025)
    short = ~app.tall & (app.height < HELD_OUT_SHORT[1] + 0.0025)
    return outfit | tall | short


def _first_allowed(palette: np.ndarray, current, allowed):
    """The first colour of ``palette`` [P] at or after ``current`` [H] (cyclically) where ``allowed``
    bool [H, P] holds: int32 [H]. Every row of ``allowed`` must have a True entry."""
    p = len(palette)
    where = jnp.asarray(_index(palette))  # colour id -> position in the palette
    order = (where[current][:, None] + jnp.arange(p)[None]) % p  # [H, P] palette positions to try
    pick = jnp.argmax(jnp.take_along_axis(allowed, order, axis=1), axis=1)
    return jnp.asarray(palette)[jnp.take_along_axis(order, pick[:, None], axis=1)[:, 0]]


def _index(palette: np.ndarray) -> np.ndarray:
    idx = np.zeros(_N, np.int32)
    idx[palette] = np.arange(len(palette))
    return idx


def allowed_pants(shirt, pants, exclude):
    """int32 [H]: ``pants`` moved to the next pants colour whose outfit with ``shirt`` is seen and which is
    not ``exclude`` [H] (-1: none) where it is not so already."""
    palette = hu.PANTS_COLORS
    ok = ~jnp.asarray(HELD_OUT_OUTFITS)[shirt[:, None], palette[None]] & (palette[None] != exclude[:, None])
    return _first_allowed(palette, pants, ok)


def allowed_shirt(shirt, pants, exclude):
    """int32 [H]: ``shirt`` moved to the next shirt colour whose outfit with ``pants`` is seen and which is
    not ``exclude`` [H] (-1: none) where it is not so already."""
    palette = hu.SHIRT_COLORS
    ok = ~jnp.asarray(HELD_OUT_OUTFITS)[palette[None], pants[:, None]] & (palette[None] != exclude[:, None])
    return _first_allowed(palette, shirt, ok)


def held_out_pants(shirt):
    """int32 [...]: the pants colour whose outfit with ``shirt`` is held out (one per shirt colour)."""
    return jnp.asarray(np.argmax(HELD_OUT_OUTFITS, axis=1).astype(np.int32))[shirt]
