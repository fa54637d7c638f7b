"""A download-free instruction tokenizer for the policy prefix (Section 6; Appendix D.1).

pi0.5 tokenizes its prompt with PaliGemma's SentencePiece vocabulary, which is a hub download. Here the
vocabulary is built from the training instructions themselves: lower-cased words (runs of letters and
digits) in order of first appearance, plus PAD (0) and UNK (1). A word never seen in training (the
language perturbation's paraphrases and synonyms) becomes UNK, so every instruction tokenizes and the
number of valid language tokens still follows the instruction's length, which is what moves the native
special-token offsets (Appendix F.3). The vocabulary is saved as `tokenizer.json` in the run directory.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from predroute.errors import UserError
from predroute.io import atomic_json

PAD, UNK = 0, 1
WORD = re.compile(r"[a-z0-9]+")
FILE = "tokenizer.json"


def words(text: str) -> list[str]:
    return WORD.findall(text.lower())


class WordTokenizer:
    """instruction -> (max_len,) int64 ids, PAD-padded and cut at max_len; `valid` masks the words."""

    def __init__(self, vocab: Sequence[str], max_len: int):
        if list(vocab[:2]) != ["<pad>", "<unk>"]:
            raise UserError("tokenizer: vocabulary must start with '<pad>', '<unk>'")
        self.vocab = list(vocab)
        self.index = {w: i for i, w in enumerate(self.vocab)}
        self.max_len = int(max_len)

    @classmethod
    def fit(cls, instructions: Iterable[str], max_len: int, capacity: int) -> WordTokenizer:
        """Vocabulary of the instructions' words in order of first appearance, at most `capacity` ids
        (the model's embedding rows) including PAD and UNK; words past capacity map to UNK."""
        vocab = ["<pad>", "<unk>"]
        seen = set(vocab)
        for text in instructions:
            for w in words(text):
                if w not in seen and len(vocab) < capacity:
                    seen.add(w)
                    vocab.append(w)
        return cls(vocab, max_len)

    def __len__(self) -> int:
        return len(self.vocab)

    def encode(self, texts: Sequence[str]) -> np.ndarray:  # -> (B, max_len) int64
        out = np.full((len(texts), self.max_len), PAD, np.int64)
        for b, text in enumerate(texts):
            ids = [self.index.get(w, UNK) for w in words(text)][: self.max_len]
            out[b, : len(ids)] = ids
        return out

    def save(self, run_dir: str | Path) -> None:
        atomic_json(Path(run_dir) / FILE, {"vocab": self.vocab, "max_len": self.max_len}, indent=1)

    @classmethod
    def load(cls, run_dir: str | Path) -> WordTokenizer:
        path = Path(run_dir) / FILE
        try:
            data = json.loads(path.read_text())
            return cls(data["vocab"], data["max_len"])
        except FileNotFoundError:
            raise UserError(f"{path}: missing (expected a policy run directory)") from None
        except (json.JSONDecodeError, KeyError, TypeError) as err:
            raise UserError(f"{path}: not a tokenizer file ({err})") from None
