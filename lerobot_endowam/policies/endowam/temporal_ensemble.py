"""Temporal ensembling of EndoWAM's bin distributions (ACT's Algorithm 2, on categorical actions).

With `n_action_steps` 1 the policy re-plans every step, and the chunks of the last `chunk_size`
steps each hold a prediction for the current one. `BinEnsembler` averages those predictions'
per-axis bin probabilities with LeRobot's ACT weights, w_i = exp(-coeff * i) with w_0 the oldest
(coeff 0: uniform; > 0: older chunks weigh more), and the policy decodes the average as it decodes
one chunk. Averaging probabilities, not bin centres, keeps argmax decoding on a bin.
"""

from __future__ import annotations

import math
from collections import deque

import torch
from torch import Tensor


class BinEnsembler:
    def __init__(self, coeff: float, chunk_size: int) -> None:
        if not math.isfinite(coeff):
            raise ValueError(f"temporal_ensemble_coeff must be a finite number, got {coeff}")
        self.coeff, self.chunk_size = coeff, chunk_size
        self._chunks: deque[Tensor] = deque(maxlen=chunk_size)  # newest last, (B, K, 3, n_bins) each

    def reset(self) -> None:
        self._chunks.clear()

    def update(self, probs: Tensor) -> Tensor:
        """Add this step's chunk of bin probabilities (B, K, 3, n_bins); -> the ensembled
        probabilities (B, 3, n_bins) for the current step."""
        if probs.ndim != 4 or probs.shape[1] != self.chunk_size:
            raise ValueError(f"expected (B, chunk_size={self.chunk_size}, 3, n_bins) probabilities, got "
                             f"{tuple(probs.shape)}")
        if self._chunks and self._chunks[-1].shape[0] != probs.shape[0]:
            raise ValueError(f"the batch changed from {self._chunks[-1].shape[0]} to {probs.shape[0]} envs without "
                             "reset(); reset the policy between episodes")
        self._chunks.append(probs)
        n = len(self._chunks)
        # The chunk made `age` steps ago predicted the current step at its position `age`.
        preds = torch.stack([chunk[:, n - 1 - i] for i, chunk in enumerate(self._chunks)])  # oldest first
        w = torch.exp(-self.coeff * torch.arange(n, dtype=probs.dtype, device=probs.device))
        return (w.view(-1, 1, 1, 1) * preds).sum(0) / w.sum()
