"""Question-answer samples about one frame, in `tokenizer.VOCAB` words (pure JAX: jit- and vmap-able, so
the same function serves recorded datasets on the host and batches drawn on the device).

    tokens, answer_mask, kind = qa_tokens(key, visible, col, shirt, pants, hat, tall, width=64, length=28)

A human is *visible* when its front-view pixel count is at least the environment's Polar-CoT threshold
``label_pixel_frac * H * W``; *the person in front of you* is the visible human whose mean column is
nearest to the image centre. Kinds (`QA_KINDS`), drawn evenly among those valid for the frame:

  attribute  (>= 1 visible) "what color shirt|pants|hat does the person in front of you wear ?"
             -> "<color> ." ("no ." for a hat when there is none).
  count      (always) "how many people are there ?" -> "<zero..eight> ." (visible humans, front view).
  match      (exactly 2 visible, their descriptions differ and their mean columns are at least
             `MATCH_MIN_SEPARATION` of the width apart) "which one matches the description of the tall
             person in the red shirt and black pants without a hat ?" -> "left ." | "right ." (the
             described one has the smaller | larger mean column). Either of the two is described, at
             random, whichever is the target: where it was always the target, which a tracking frame
             holds near the centre, a trained head answered from the place alone (docs/design.md,
             section 6). (``:`` is not a vocabulary word, hence "of".)
  yes_no     (>= 1 visible) "does the person in front of you wear a <color> shirt ?" or "... wear <color>
             pants ?" -> "yes ." | "no ." (true colour or a different one of that garment's palette, 50/50).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from trackvla_jax.sim import humans as hu
from trackvla_jax.tokenizer import COLOR_NAMES, PAD_ID, VOCAB, WordTokenizer

__all__ = [
    "MATCH_MIN_SEPARATION",
    "MAX_ANSWER_WORDS",
    "MAX_QUESTION_WORDS",
    "QA_KINDS",
    "appearance_code",
    "describe",
    "match_question",
    "qa_sample",
    "qa_tokens",
    "qa_validity",
    "visible_humans",
]

QA_KINDS = ("attribute", "count", "match", "yes_no")
MATCH_MIN_SEPARATION = 0.1  # fraction of the image width between the two mean columns of a match question
MAX_QUESTION_WORDS = 21  # the longest question (match, with a hat colour)
MAX_ANSWER_WORDS = 2
_SLOTS = MAX_QUESTION_WORDS + MAX_ANSWER_WORDS

_TOK = WordTokenizer()
_COLOR_IDS = np.array([_TOK.id(c) for c in COLOR_NAMES], np.int32)
_NUMBER_IDS = np.array([_TOK.id(w) for w in "zero one two three four five six seven eight".split()], np.int32)
_PALETTES = np.zeros((2, len(COLOR_NAMES)), bool)  # yes_no's other colour: shirt, pants
_PALETTES[0, hu.SHIRT_COLORS], _PALETTES[1, hu.PANTS_COLORS] = True, True


def _color(i):
    """The word id of colour index ``i`` (traced or not)."""
    return jnp.asarray(_COLOR_IDS)[i]


def _w(words: str) -> np.ndarray:
    return np.array([_TOK.id(w) for w in words.split()], np.int32)


def _seg(ids, present=True, answer=False):
    """A run of word slots: ids int32 [n], whether each is said, whether it is the answer."""
    ids = jnp.atleast_1d(jnp.asarray(ids, jnp.int32))
    flags = (jnp.broadcast_to(jnp.asarray(x), ids.shape) for x in (present, answer))
    return ids, *flags


def _cat(*segs):
    """The segments as [_SLOTS] slots (unsaid slots at the end)."""
    ids, said, ans = (jnp.concatenate(x) for x in zip(*segs))
    pad = _SLOTS - ids.shape[0]
    return jnp.pad(ids, (0, pad)), jnp.pad(said, (0, pad)), jnp.pad(ans, (0, pad))


def _describe_segs(shirt, pants, hat, tall):
    """The slots of "the tall person in the red shirt and black pants with a red hat" ("without a hat")."""
    return (
        _seg(_w("the")), _seg(jnp.where(tall, _TOK.id("tall"), _TOK.id("short"))), _seg(_w("person in the")),
        _seg(_color(shirt)), _seg(_w("shirt and")), _seg(_color(pants)), _seg(_w("pants")),
        _seg(jnp.where(hat >= 0, _TOK.id("with"), _TOK.id("without"))), _seg(_w("a")),
        _seg(_color(jnp.maximum(hat, 0)), hat >= 0), _seg(_w("hat")),
    )  # fmt: skip


def _match_segs(shirt, pants, hat, tall):
    """The slots of the match question describing one human."""
    lead = _seg(_w("which one matches the description of"))
    return (lead, *_describe_segs(shirt, pants, hat, tall), _seg(_w("?")))


def _said_words(segs) -> list[str]:
    ids, said, _ = _cat(*segs)
    return [VOCAB[int(i)] for i, s in zip(ids, said) if s]


def _human(shirt, pants, hat, tall):
    return jnp.int32(shirt), jnp.int32(pants), jnp.int32(hat), jnp.bool_(tall)


def describe(shirt: int, pants: int, hat: int, tall: bool) -> list[str]:
    """Words describing one human, as a match question says them (hat -1: no hat)."""
    return _said_words(_describe_segs(*_human(shirt, pants, hat, tall)))


def match_question(shirt: int, pants: int, hat: int, tall: bool) -> list[str]:
    """The words of the match question that describes one human, as `qa_sample` asks it."""
    return _said_words(_match_segs(*_human(shirt, pants, hat, tall)))


def visible_humans(pixels, active, threshold):
    """bool [..., Hm]: active humans with at least ``threshold`` pixels (``pixels`` int [..., Hm])."""
    return (jnp.asarray(pixels) >= threshold) & jnp.asarray(active, bool)


def appearance_code(shirt, pants, hat, tall):
    """int [..., Hm], equal for two humans iff `describe` gives them the same words."""
    shirt, pants, hat, tall = (jnp.asarray(x) for x in (shirt, pants, hat, tall))
    return ((shirt * 16 + pants) * 16 + hat + 1) * 2 + tall


def _first_two(visible):
    """Slots of the first two visible humans (meaningless where fewer are visible)."""
    a = jnp.argmax(visible, -1)
    later = visible & (jnp.arange(visible.shape[-1]) > a[..., None])
    return a, jnp.argmax(later, -1)


def qa_validity(visible, col, code, width: int):
    """Which question kinds (`QA_KINDS` order) are valid for each frame.

    Args:
      visible: bool [F, Hm] visible humans in the front view. col: float [F, Hm] their mean columns.
      code: int [F, Hm] appearance codes (equal iff the descriptions are equal). width: image width.
    Returns:
      bool [F, 4].
    """
    visible = jnp.asarray(visible, bool)
    a, b = _first_two(visible)
    pick = lambda x, i: jnp.take_along_axis(jnp.asarray(x), i[..., None], -1)[..., 0]
    sep = jnp.abs(pick(col, a) - pick(col, b)) >= MATCH_MIN_SEPARATION * width
    match = (visible.sum(-1) == 2) & (pick(code, a) != pick(code, b)) & sep
    anyone = visible.sum(-1) >= 1
    return jnp.stack([anyone, jnp.ones_like(anyone), match, anyone], -1)


def qa_sample(key, kind, visible, col, shirt, pants, hat, tall, width: int):
    """One question and its answer about one frame, as word slots.

    Args:
      key: PRNG key. kind: int [] index into `QA_KINDS`, valid for the frame (`qa_validity`).
      visible: bool [Hm] visible humans (front view). col: float [Hm] their mean columns.
      shirt, pants, hat: int [Hm] colour indices (hat -1: none). tall: bool [Hm]. width: image width.
    Returns:
      ids int32 [S], said bool [S], answer bool [S] (S = MAX_QUESTION_WORDS + MAX_ANSWER_WORDS): the
      question's words, then the answer's, each where ``said``.
    """
    visible, col, shirt, pants, hat, tall = (jnp.asarray(x) for x in (visible, col, shirt, pants, hat, tall))
    k_garment, k_side, k_yes, k_color = jax.random.split(key, 4)
    front = jnp.argmin(jnp.where(visible, jnp.abs(col - (width - 1) / 2), jnp.inf))
    dot = _seg(_w("."), answer=True)

    def attribute():  # "what color shirt|pants|hat does the person in front of you wear ?" -> "<color> ."
        g = jax.random.randint(k_garment, (), 0, 3)
        value = jnp.stack([shirt, pants, hat])[g, front]
        answer = jnp.where(value < 0, _TOK.id("no"), _color(jnp.maximum(value, 0)))
        garment = jnp.asarray(_w("shirt pants hat"))[g]
        question = (_seg(_w("what color")), _seg(garment), _seg(_w("does the person in front of you wear ?")))
        return _cat(*question, _seg(answer, answer=True), dot)

    def count():  # "how many people are there ?" -> "<zero..eight> ."
        n = jnp.minimum(visible.sum(), len(_NUMBER_IDS) - 1)
        number = jnp.asarray(_NUMBER_IDS)[n]
        return _cat(_seg(_w("how many people are there ?")), _seg(number, answer=True), dot)

    def match():  # either of the two is described, at random: its place in the frame says nothing
        a, b = _first_two(visible)
        swap = jax.random.bernoulli(k_side)
        described, other = jnp.where(swap, b, a), jnp.where(swap, a, b)
        question = _match_segs(shirt[described], pants[described], hat[described], tall[described])
        side = jnp.where(col[described] < col[other], _TOK.id("left"), _TOK.id("right"))
        return _cat(*question, _seg(side, answer=True), dot)

    def yes_no():  # "does the person in front of you wear a <c> shirt ?" | "... wear <c> pants ?"
        g = jax.random.randint(k_garment, (), 0, 2)
        true = jnp.stack([shirt, pants])[g, front]
        others = jnp.asarray(_PALETTES)[g] & (jnp.arange(len(COLOR_NAMES)) != true)
        yes = jax.random.bernoulli(k_yes)
        color = jnp.where(yes, true, jax.random.categorical(k_color, jnp.where(others, 0.0, -jnp.inf)))
        garment = jnp.asarray(_w("shirt pants"))[g]
        question = (_seg(_w("does the person in front of you wear")), _seg(_w("a"), g == 0),
                    _seg(_color(color)), _seg(garment), _seg(_w("?")))  # fmt: skip
        answer = jnp.where(yes, _TOK.id("yes"), _TOK.id("no"))
        return _cat(*question, _seg(answer, answer=True), dot)

    return jax.lax.switch(kind, (attribute, count, match, yes_no))


@functools.partial(jax.jit, static_argnames=("width", "length"))
def qa_tokens(key, visible, col, shirt, pants, hat, tall, *, width: int, length: int):
    """A question-answer token row per frame, of a kind drawn evenly among those valid for it.

    Args:
      key: PRNG key. visible: bool [B, Hm]; col: float [B, Hm]; shirt, pants, hat: int [B, Hm]; tall: bool
        [B, Hm] (as `qa_sample`). width: image width. length: L >= MAX_QUESTION_WORDS + MAX_ANSWER_WORDS.
    Returns:
      tokens int32 [B, L]: question word ids, then answer word ids, then <pad> (0); answer_mask bool
      [B, L]: True exactly at the answer tokens; kind int32 [B].
    """
    if length < _SLOTS:
        raise ValueError(f"length: expected >= {_SLOTS} (the question and answer words), got {length}")
    code = appearance_code(shirt, pants, hat, tall)
    valid = qa_validity(visible, col, code, width)
    k_kind, k_q = jax.random.split(key)
    kind = jnp.argmax(jnp.where(valid, jax.random.uniform(k_kind, valid.shape), -1.0), -1).astype(jnp.int32)
    keys = jax.random.split(k_q, kind.shape[0])
    sample = lambda k, *x: qa_sample(k, *x, width=width)
    ids, said, answer = jax.vmap(sample)(keys, kind, visible, col, shirt, pants, hat, tall)
    order = jnp.argsort(~said, axis=-1, stable=True)  # said slots first, in order
    said = jnp.take_along_axis(said, order, -1)
    tokens = jnp.where(said, jnp.take_along_axis(ids, order, -1), PAD_ID)
    answer = jnp.take_along_axis(answer, order, -1) & said
    pad = ((0, 0), (0, length - _SLOTS))
    return jnp.pad(tokens, pad).astype(jnp.int32), jnp.pad(answer, pad), kind
