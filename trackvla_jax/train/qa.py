"""Question-answer samples about one recorded frame, in `tokenizer.VOCAB` words (pure numpy).

    tokens, answer_mask = qa_tokens(rng, kind, facts, length=28)

A human is *visible* when its front-view pixel count is at least the environment's Polar-CoT threshold
``label_pixel_frac * H * W``; *the person in front of you* is the visible human whose mean column is
nearest to the image centre. Kinds (`QA_KINDS`), drawn evenly among those valid for the frame:

  attribute  (>= 1 visible) "what color shirt|pants|hat does the person in front of you wear ?"
             -> "<color> ." ("no ." for a hat when there is none).
  count      (always) "how many people are there ?" -> "<zero..eight> ." (visible humans, front view).
  match      (exactly 2 visible, their descriptions differ and their mean columns are at least
             `MATCH_MIN_SEPARATION` of the width apart) "which one matches the description of the tall
             person in the red shirt and black pants without a hat ?" -> "left ." | "right ." (the
             described one has the smaller | larger mean column). The target is described when it is one
             of the two, otherwise one of them at random. (``:`` is not a vocabulary word, hence "of".)
  yes_no     (>= 1 visible) "does the person in front of you wear a <color> shirt ?" or "... wear <color>
             pants ?" -> "yes ." | "no ." (true colour or a different one of that garment's palette, 50/50).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from trackvla_jax.sim import humans as hu
from trackvla_jax.tokenizer import COLOR_NAMES, PAD_ID, WordTokenizer

__all__ = [
    "MATCH_MIN_SEPARATION",
    "MAX_ANSWER_WORDS",
    "MAX_QUESTION_WORDS",
    "QA_KINDS",
    "appearance_code",
    "describe",
    "qa_tokens",
    "qa_validity",
    "visible_humans",
]

QA_KINDS = ("attribute", "count", "match", "yes_no")
MATCH_MIN_SEPARATION = 0.1  # fraction of the image width between the two mean columns of a match question
MAX_QUESTION_WORDS = 21  # the longest question (match, with a hat colour)
MAX_ANSWER_WORDS = 2

_TOK = WordTokenizer()
_NUMBER_WORDS = ("zero", "one", "two", "three", "four", "five", "six", "seven", "eight")


def _color(i) -> str:
    return COLOR_NAMES[int(i)]


def describe(shirt: int, pants: int, hat: int, tall: bool) -> list[str]:
    """Words describing one human: "the tall person in the red shirt and black pants with a red hat"."""
    words = ["the", "tall" if tall else "short", "person", "in", "the", _color(shirt), "shirt", "and"]
    words += [_color(pants), "pants"]
    words += ["with", "a", _color(hat), "hat"] if hat >= 0 else ["without", "a", "hat"]
    return words


def visible_humans(pixels, active, threshold) -> np.ndarray:
    """bool [..., Hm]: active humans with at least ``threshold`` pixels (``pixels`` int [..., Hm])."""
    return (np.asarray(pixels) >= threshold) & np.asarray(active, bool)


def _front_person(visible, col, width) -> int:
    """Slot of the visible human whose mean column is nearest to the image centre (-1 if none)."""
    idx = np.nonzero(visible)[0]
    if idx.size == 0:
        return -1
    return int(idx[np.argmin(np.abs(col[idx] - (width - 1) / 2))])


def appearance_code(shirt, pants, hat, tall):
    """int [..., Hm], equal for two humans iff `describe` gives them the same words."""
    return ((np.asarray(shirt) * 16 + np.asarray(pants)) * 16 + np.asarray(hat) + 1) * 2 + np.asarray(tall)


def qa_validity(visible, col, code, width: int) -> np.ndarray:
    """Which question kinds (`QA_KINDS` order) are valid for each frame.

    Args:
      visible: bool [F, Hm] visible humans in the front view. col: float [F, Hm] their mean columns.
      code: int [F, Hm] appearance codes (equal iff the descriptions are equal). width: image width.
    Returns:
      bool [F, 4].
    """
    visible = np.asarray(visible, bool)
    n = visible.sum(-1)
    hm = visible.shape[-1]
    first = np.argmax(visible, -1)
    last = hm - 1 - np.argmax(visible[:, ::-1], -1)
    rows = np.arange(len(visible))
    sep = np.abs(col[rows, first] - col[rows, last]) >= MATCH_MIN_SEPARATION * width
    match = (n == 2) & (code[rows, first] != code[rows, last]) & sep
    anyone = n >= 1
    return np.stack([anyone, np.ones_like(anyone), match, anyone], -1)


def _q_attribute(rng, f) -> tuple[list[str], list[str]]:
    h = _front_person(f["visible"], f["col"], f["width"])
    garment = ("shirt", "pants", "hat")[rng.integers(3)]
    question = ["what", "color", garment, "does", "the", "person", "in", "front", "of", "you", "wear", "?"]
    value = int(f[garment][h])
    answer = "no" if value < 0 else _color(value)
    return question, [answer, "."]


def _q_count(rng, f) -> tuple[list[str], list[str]]:
    del rng
    return ["how", "many", "people", "are", "there", "?"], [_NUMBER_WORDS[int(f["visible"].sum())], "."]


def _q_match(rng, f) -> tuple[list[str], list[str]]:
    a, b = np.nonzero(f["visible"])[0][:2]
    if a == 0:
        described, other = a, b
    else:
        described, other = (a, b) if rng.integers(2) == 0 else (b, a)
    words = describe(f["shirt"][described], f["pants"][described], f["hat"][described], f["tall"][described])
    question = ["which", "one", "matches", "the", "description", "of", *words, "?"]
    side = "left" if f["col"][described] < f["col"][other] else "right"
    return question, [side, "."]


def _q_yes_no(rng, f) -> tuple[list[str], list[str]]:
    h = _front_person(f["visible"], f["col"], f["width"])
    garment = ("shirt", "pants")[rng.integers(2)]
    true = int(f[garment][h])
    yes = bool(rng.integers(2))
    if yes:
        color = true
    else:
        palette = hu.SHIRT_COLORS if garment == "shirt" else hu.PANTS_COLORS
        color = int(rng.choice(palette[palette != true]))
    lead = ["does", "the", "person", "in", "front", "of", "you", "wear"]
    tail = ["a", _color(color), "shirt", "?"] if garment == "shirt" else [_color(color), "pants", "?"]
    return lead + tail, ["yes" if yes else "no", "."]


_QA_MAKERS = (_q_attribute, _q_count, _q_match, _q_yes_no)


def qa_tokens(
    rng: np.random.Generator, kind, facts: Sequence[dict], length: int
) -> tuple[np.ndarray, np.ndarray]:
    """Token rows of one question and its answer per sample, drawn in sample order from ``rng``.

    Args:
      kind: int [B] index into `QA_KINDS`, valid for the sample (`qa_validity`).
      facts: B dicts of one frame: visible bool [Hm], col float [Hm] (front view), width (image width),
        shirt, pants, hat int [Hm], tall bool [Hm].
      length: L >= MAX_QUESTION_WORDS + MAX_ANSWER_WORDS.
    Returns:
      tokens int32 [B, L]: question word ids, then answer word ids, then <pad> (0); answer_mask bool
      [B, L]: True exactly at the answer tokens.
    """
    tokens = np.full((len(facts), length), PAD_ID, np.int32)
    answer_mask = np.zeros((len(facts), length), bool)
    for b, f in enumerate(facts):
        q, ans = _QA_MAKERS[kind[b]](rng, f)
        ids = [_TOK.id(w) for w in q + ans]
        tokens[b, : len(ids)] = ids
        answer_mask[b, len(q) : len(ids)] = True
    return tokens, answer_mask
