"""Helpers for the tests against the official OMG fixtures (../shared/official, README inside).

The fixtures replace T5 by a *text table* (``captions``, ``hidden [K,50,768]``, ``num_tokens``): the
official code ran with those embeddings as its text encoder's output. :class:`TableTextEncoder` is the
test-only text encoder that injects them through our text plugin's own code path (token ids, masks,
the null prompt), so only the frozen network is swapped.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from omg_core.conditioning import Condition
from omg_core.model.denoiser import OMGDenoiser
from omg_modalities.text.modeling import ATTENTION_MASK_KEY, TextEncoder

TOKENS_PER_CAPTION = 1000  # token id = caption index * 1000 + position: decodable back to its table row


class _TableFrozen:
    """Stands in for :class:`omg_modalities.text.frozen.FrozenTextEncoder`: token ids -> table rows."""

    def __init__(self, hidden: np.ndarray, num_tokens: np.ndarray) -> None:
        self.hidden = torch.from_numpy(hidden)
        self.num_tokens = num_tokens
        self.width = hidden.shape[-1]

    def encode(self, sequences: list[tuple[int, ...]]) -> list[Tensor]:
        out = []
        for sequence in sequences:
            row = sequence[0] // TOKENS_PER_CAPTION
            assert len(sequence) == int(self.num_tokens[row]), (sequence, self.num_tokens[row])
            out.append(self.hidden[row, : len(sequence)].float())
        return out


class TableTextEncoder(TextEncoder):
    """A TextEncoder whose frozen network is the fixture's text table (the null prompt is its "" row)."""

    def __init__(self, table: dict[str, np.ndarray], *, null_prompt: str | None = "") -> None:
        super().__init__("fixture-text-table", int(table["hidden"].shape[-1]), null_prompt=null_prompt)
        self.captions = [str(c) for c in table["captions"]]
        self._frozen = _TableFrozen(table["hidden"], table["num_tokens"])

    def frozen(self) -> _TableFrozen:  # type: ignore[override]
        return self._frozen

    def _null_tokens(self) -> tuple[int, ...]:
        return self.ids("")

    def ids(self, caption: str) -> tuple[int, ...]:
        row = self.captions.index(caption)
        return tuple(row * TOKENS_PER_CAPTION + j for j in range(int(self._frozen.num_tokens[row])))


def load_table(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {key: data[key] for key in data.files}


def text_condition(encoder: TableTextEncoder, captions: list[str], has_text: np.ndarray, length: int = 50) -> Condition:
    """The batched text Condition our text plugin would make: token ids, attention, mask = has_text."""
    ids = torch.zeros(len(captions), length, dtype=torch.long)
    attention = torch.zeros(len(captions), length, dtype=torch.long)
    for row, (caption, present) in enumerate(zip(captions, has_text)):
        if present:
            tokens = encoder.ids(caption)
            ids[row, : len(tokens)] = torch.tensor(tokens)
            attention[row, : len(tokens)] = 1
    return Condition(value=ids, mask=attention.bool(), extra={ATTENTION_MASK_KEY: attention})


def use_table(model: OMGDenoiser, table: dict[str, np.ndarray]) -> TableTextEncoder:
    """Swap the text plugin's encoder of ``model`` for the table (its projection stays the imported one)."""
    encoder = TableTextEncoder(table)
    model.modality_modules["text"].encoder = encoder
    return encoder
