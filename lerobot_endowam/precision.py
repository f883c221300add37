"""Whether this CPU does bfloat16 arithmetic, in a module that imports torch alone (the scripts ask
it before they choose a precision; the policy's modules import LeRobot)."""

import torch


def cpu_has_bfloat16() -> bool:
    """Whether this CPU does bfloat16 arithmetic in hardware (AVX512-BF16 or AMX); without it torch
    emulates bfloat16 and autocast makes a step slower, not faster."""
    return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
