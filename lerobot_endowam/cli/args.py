"""argparse types shared by the entry points: bad values end in argparse's usage error, not a traceback."""

from __future__ import annotations

import argparse


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def image_size(text: str) -> int:
    """The env's image side: an int in [32, 1024] (EndoscopeEnv's range)."""
    value = int(text)
    if not 32 <= value <= 1024:
        raise argparse.ArgumentTypeError(f"must be an image side in [32, 1024] pixels, got {value}")
    return value
