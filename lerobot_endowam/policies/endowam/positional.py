"""The fixed sin/cos position code, shared by the world model's hashed text embedding and the
readers of H (`action_expert.grid_positions`); its own module so that neither imports the other.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor


def sinusoid(pos: Tensor, dim: int) -> Tensor:
    """(N,) positions -> (N, dim) fixed sin/cos code."""
    half = dim // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=pos.device) / half)
    ang = pos.float()[:, None] * freq[None]
    out = torch.cat([ang.sin(), ang.cos()], dim=-1)
    return F.pad(out, (0, dim - 2 * half))
