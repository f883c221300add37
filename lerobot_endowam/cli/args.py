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
    """The env's image side: an int in optics.IMAGE_SIZE_RANGE (EndoscopeEnv's range)."""
    from lerobot_env_endoscope.optics import IMAGE_SIZE_RANGE

    value, (lo, hi) = int(text), IMAGE_SIZE_RANGE
    if not lo <= value <= hi:
        raise argparse.ArgumentTypeError(f"must be an image side in [{lo}, {hi}] pixels, got {value}")
    return value


def n_bins(text: str) -> int:
    """Bins per action axis: what `LabelRule` accepts (an int >= 2)."""
    from lerobot_endowam.endomotion.labels import LabelRule

    value = int(text)
    try:
        LabelRule(n_bins=value)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return value
