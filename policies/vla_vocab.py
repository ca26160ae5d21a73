"""Word vocabulary of the built-in VLA's language encoder.

Built from the shipped task configs (every task's instruction and paraphrases), so an
instruction-shift paraphrase tokenises into known words whose embeddings the demos
(canonical instructions only) never trained. Id 0 = <pad>, 1 = <unk>.
"""

from __future__ import annotations

import re

import numpy as np
import numpy.typing as npt

PAD, UNK = 0, 1
_WORD = re.compile(r"[a-z0-9]+")


def words_of(text: str) -> list[str]:
    """Lower-case alphanumeric words of `text`."""
    return _WORD.findall(text.lower())


class Vocab:
    """words: the vocabulary in id order, ids 0 and 1 reserved for <pad> and <unk>."""

    def __init__(self, words: list[str]):
        if words[:2] != ["<pad>", "<unk>"]:
            raise ValueError("vocabulary must start with '<pad>', '<unk>'")
        if len(set(words)) != len(words):
            raise ValueError("vocabulary has duplicate words")
        self.words = list(words)
        self._ids = {w: i for i, w in enumerate(words)}

    def __len__(self) -> int:
        return len(self.words)

    @classmethod
    def from_texts(cls, texts: list[str]) -> Vocab:
        seen: dict[str, None] = {}
        for text in texts:
            for w in words_of(text):
                seen.setdefault(w, None)
        return cls(["<pad>", "<unk>", *sorted(seen)])

    @classmethod
    def from_tasks(cls) -> Vocab:
        """Every instruction and paraphrase of the shipped tasks."""
        from vlaconf.sim.task_config import load_task
        from vlaconf.sim.tasks import task_names

        texts: list[str] = []
        for name in task_names():
            cfg = load_task(name)
            texts += [cfg.instruction, *cfg.paraphrases]
        return cls.from_texts(texts)

    def encode(self, text: str, max_words: int
               ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
        """text -> (ids (max_words,) int64, mask (max_words,) bool True = a word); words past
        `max_words` are cut. An empty text gives one <unk> token so the mask is never empty."""
        ids = [self._ids.get(w, UNK) for w in words_of(text)][:max_words] or [UNK]
        out = np.full(max_words, PAD, dtype=np.int64)
        out[: len(ids)] = ids
        return out, out != PAD
