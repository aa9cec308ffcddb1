"""Tokenizers: a built-in word-level one for the benchmark's language, and a wrapper for a real one.

`WordTokenizer` covers every word the benchmark's instructions and question-answer samples use, so tiny
models train on it without any download. `HFTokenizer` loads a Qwen2 ``tokenizer.json`` from a local path
through the ``tokenizers`` library for the full-size configs.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["COLOR_NAMES", "PAD_ID", "UNK_ID", "VOCAB", "HFTokenizer", "WordTokenizer"]

# Colour words used for clothes and hats, in palette order (trackvla_jax.sim.humans holds their RGB).
COLOR_NAMES = (
    "red", "blue", "green", "yellow", "white", "black", "orange", "purple", "gray", "pink", "brown",
)  # fmt: skip

_WORDS = (
    # instructions
    "follow the a an person man woman in and with without wearing shirt pants hat tall short "
    "of front you who is nearest to closest walking ahead "
    # question answering
    "what color does target wear have on which one matches description left right yes no "
    "are there how many people two three four five six seven eight zero one answer question "
    "first second describes shown image ? ."
).split()

PAD_ID, UNK_ID = 0, 1
VOCAB: tuple[str, ...] = ("<pad>", "<unk>", *dict.fromkeys((*_WORDS, *COLOR_NAMES)))


class WordTokenizer:
    """Lower-cased, whitespace/punctuation split word tokenizer over a fixed vocabulary.

    ``encode(text, max_len)`` -> (ids int32 [max_len], mask bool [max_len]), right-padded with ``<pad>``;
    unknown words map to ``<unk>``. Too long a text raises ValueError (never truncated silently).
    """

    def __init__(self, vocab: Sequence[str] = VOCAB):
        if len(vocab) < 2 or vocab[0] != "<pad>" or vocab[1] != "<unk>":
            raise ValueError("vocab: expected '<pad>' and '<unk>' as its first two entries")
        self.vocab = tuple(vocab)
        self.index = {w: i for i, w in enumerate(self.vocab)}
        if len(self.index) != len(self.vocab):
            raise ValueError("vocab: expected unique words")

    @property
    def vocab_size(self) -> int:
        return len(self.vocab)

    def id(self, word: str) -> int:
        """The id of one known word (KeyError naming it otherwise)."""
        try:
            return self.index[word]
        except KeyError:
            raise KeyError(f"word: {word!r} is not in the vocabulary") from None

    def words(self, text: str) -> list[str]:
        return re.findall(r"[a-z']+|[?.]", text.lower())

    def encode(self, text: str, max_len: int) -> tuple[np.ndarray, np.ndarray]:
        ids = [self.index.get(w, UNK_ID) for w in self.words(text)]
        if len(ids) > max_len:
            raise ValueError(f"text: {len(ids)} tokens do not fit max_len={max_len}: {text!r}")
        out = np.full(max_len, PAD_ID, np.int32)
        out[: len(ids)] = ids
        return out, out != PAD_ID

    def decode(self, ids) -> str:
        return " ".join(self.vocab[int(i)] for i in np.asarray(ids).ravel() if int(i) != PAD_ID)


class HFTokenizer:
    """A Hugging Face ``tokenizer.json`` (e.g. Qwen2's) read from a local file or folder; no downloads."""

    def __init__(self, path: str | os.PathLike):
        try:
            from tokenizers import Tokenizer
        except ImportError as e:  # pragma: no cover - depends on the environment
            raise ImportError("HFTokenizer needs the `tokenizers` package (pip install tokenizers)") from e
        path = Path(path)
        file = path / "tokenizer.json" if path.is_dir() else path
        if not file.exists():
            raise FileNotFoundError(f"path: no tokenizer.json at {path}")
        self._tok = Tokenizer.from_file(str(file))

    @property
    def vocab_size(self) -> int:
        return self._tok.get_vocab_size()

    def encode(self, text: str, max_len: int, pad_id: int = 0) -> tuple[np.ndarray, np.ndarray]:
        ids = self._tok.encode(text, add_special_tokens=False).ids
        if len(ids) > max_len:
            raise ValueError(f"text: {len(ids)} tokens do not fit max_len={max_len}: {text!r}")
        out = np.full(max_len, pad_id, np.int32)
        out[: len(ids)] = ids
        mask = np.zeros(max_len, bool)
        mask[: len(ids)] = True
        return out, mask

    def decode(self, ids) -> str:
        return self._tok.decode([int(i) for i in np.asarray(ids).ravel()])
