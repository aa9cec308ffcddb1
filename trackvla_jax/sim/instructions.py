"""The tracking instruction, generated from the target's attributes with the word-level tokenizer
(`trackvla_jax.tokenizer`) as static-length ids inside jit, and decoded back to text."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from trackvla_jax.sim import humans as hu
from trackvla_jax.tokenizer import COLOR_NAMES, PAD_ID, WordTokenizer

__all__ = ["INSTRUCTION_LEN", "instruction_ids", "instruction_text"]

INSTRUCTION_LEN = 16
_TOK = WordTokenizer()


def _w(word: str) -> int:
    return _TOK.id(word)


_COLOR_IDS = np.array([_w(c) for c in COLOR_NAMES], np.int32)
_AMBIGUOUS = _TOK.encode("follow the person in front of you", INSTRUCTION_LEN)[0]


def instruction_ids(app: hu.Appearance, index: int = 0, ambiguous=False) -> jax.Array:
    """int32 [INSTRUCTION_LEN]: "follow the {tall|short} person in the {c} shirt and {c} pants
    {with a {c} hat | without a hat}" for human ``index``, or the ambiguous AT sentence."""
    colors = jnp.asarray(_COLOR_IDS)
    height = jnp.where(app.tall[index], _w("tall"), _w("short"))
    has_hat = app.hat[index] >= 0
    words = [
        _w("follow"), _w("the"), height, _w("person"), _w("in"), _w("the"), colors[app.shirt[index]],
        _w("shirt"), _w("and"), colors[app.pants[index]], _w("pants"),
        jnp.where(has_hat, _w("with"), _w("without")), _w("a"),
        jnp.where(has_hat, colors[jnp.maximum(app.hat[index], 0)], _w("hat")),
        jnp.where(has_hat, _w("hat"), PAD_ID), PAD_ID,
    ]  # fmt: skip
    ids = jnp.stack([jnp.asarray(x, jnp.int32) for x in words])
    return jnp.where(jnp.asarray(ambiguous), jnp.asarray(_AMBIGUOUS), ids)


def instruction_text(ids) -> str:
    return _TOK.decode(ids)
