"""Frozen text embeddings of the instruction, computed once per string and cached.

The small preset's hashed word embedding and the 2B preset's Cosmos (Qwen2.5-VL) prompt embeddings;
not modules of the DiT: nothing here is trained or checkpointed.
"""

from __future__ import annotations

import logging
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from ..positional import sinusoid
from .loading import _is_local

logger = logging.getLogger(__name__)


class TextEmbedder:
    """instruction strings -> (embeddings (B, S, D), mask (B, S) bool or None); cached per string.

    Not an nn.Module on purpose: it has no trainable state and nothing of it is checkpointed.
    """

    def __init__(self) -> None:
        self._cache: dict[str, tuple[Tensor, Tensor | None]] = {}

    def _embed_one(self, text: str) -> tuple[Tensor, Tensor | None]:
        raise NotImplementedError

    def __call__(
        self, texts: Sequence[str], device: torch.device, cache: bool = True
    ) -> tuple[Tensor, Tensor | None]:
        rows = {}
        for text in dict.fromkeys(texts):
            rows[text] = self._cache.get(text) or self._embed_one(text)
            if cache:
                self._cache[text] = rows[text]
        embs, masks = zip(*(rows[t] for t in texts), strict=True)
        emb = torch.stack(embs).to(device)
        mask = None if masks[0] is None else torch.stack(masks).to(device)
        return emb, mask


class HashedTextEmbedder(TextEmbedder):
    """Parameter-free stand-in for the text encoder (small preset): each lower-cased word maps to a
    fixed standard-normal vector seeded by its CRC32, plus a sinusoidal position code; padded to
    `max_tokens` with a mask. The DiT's cross-attention learns what the words mean; a task string
    never seen in training still embeds (unknown words get their own fixed vectors)."""

    def __init__(self, dim: int, max_tokens: int) -> None:
        super().__init__()
        self.dim, self.max_tokens = dim, max_tokens

    def _embed_one(self, text: str) -> tuple[Tensor, Tensor]:
        words = "".join(ch if ch.isalnum() else " " for ch in text.lower()).split()
        if len(words) > self.max_tokens:
            logger.warning(
                "Instruction longer than text_max_tokens=%d words, truncated: %r", self.max_tokens, text
            )
            words = words[: self.max_tokens]
        words = words or [""]  # one token even for a string without words: an all-masked row is NaN
        emb = torch.zeros(self.max_tokens, self.dim)
        for i, word in enumerate(words):
            gen = torch.Generator().manual_seed(zlib.crc32(word.encode()))
            emb[i] = torch.randn(self.dim, generator=gen)
        emb[: len(words)] += 0.5 * sinusoid(torch.arange(len(words), dtype=torch.float32), self.dim)
        mask = torch.zeros(self.max_tokens, dtype=torch.bool)
        mask[: len(words)] = True
        return emb, mask


class CosmosPromptEmbedder(TextEmbedder):
    """Frozen Qwen2.5-VL prompt embeddings exactly as `Cosmos2_5_PredictBasePipeline` computes them
    (its own `_get_prompt_embeds`: chat template, every layer normalised and concatenated, 512
    tokens, no mask). The 7B encoder loads lazily on the first unseen instruction and can be
    dropped with `release()` once the instructions are cached."""

    def __init__(self, path: str, revision: str | None, max_tokens: int, dtype: torch.dtype) -> None:
        super().__init__()
        self.path, self.revision, self.max_tokens, self.dtype = path, revision, max_tokens, dtype
        self._encoder: Any = None

    def _load(self) -> Any:
        from transformers import AutoTokenizer, Qwen2_5_VLForConditionalGeneration

        device = "cuda" if torch.cuda.is_available() else "cpu"
        kw = {"revision": self.revision} if self.revision and not _is_local(self.path) else {}
        tokenizer = AutoTokenizer.from_pretrained(self.path, subfolder="tokenizer", **kw)
        model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
            self.path, subfolder="text_encoder", dtype=self.dtype, **kw
        )
        return _PromptEncoderShim(tokenizer, model.to(device).eval().requires_grad_(False))

    @torch.no_grad()
    def _embed_one(self, text: str) -> tuple[Tensor, None]:
        from diffusers import Cosmos2_5_PredictBasePipeline

        if self._encoder is None:
            self._encoder = self._load()
        shim = self._encoder
        emb = Cosmos2_5_PredictBasePipeline._get_prompt_embeds(
            shim, prompt=text, max_sequence_length=self.max_tokens, device=shim.device, dtype=self.dtype
        )
        return emb[0].cpu(), None

    def release(self) -> None:
        self._encoder = None


@dataclass
class _PromptEncoderShim:
    """The two attributes `Cosmos2_5_PredictBasePipeline._get_prompt_embeds` reads from `self`."""

    tokenizer: Any
    text_encoder: Any

    @property
    def device(self) -> torch.device:
        return next(self.text_encoder.parameters()).device
