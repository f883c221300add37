"""argparse types shared by the entry points: bad values end in argparse's usage error, not a traceback."""

from __future__ import annotations

import argparse
import re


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


# What the entry points set on lerobot-eval's policy themselves; an option may not override them.
RESERVED_POLICY_OPTIONS = ("path", "type", "device")


def policy_option(text: str) -> str:
    """KEY=VALUE for lerobot-eval's --policy.KEY=VALUE (e.g. use_amp=false), its form only; the
    entry points check the value against the policy's config (policies.loading.policy_config)."""
    key, sep, value = text.partition("=")
    if not sep or not value or not re.fullmatch(r"[A-Za-z][A-Za-z0-9_.]*", key):
        raise argparse.ArgumentTypeError(
            f"must be KEY=VALUE with a config field as KEY (e.g. use_amp=false), got {text!r}"
        )
    if key in RESERVED_POLICY_OPTIONS:
        raise argparse.ArgumentTypeError(
            f"{key} is set by this command itself (use its own flag), got {text!r}"
        )
    return text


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


def add_rule_options(p: argparse.ArgumentParser) -> None:
    """The labelling rule's options beyond its bins (LabelRule.roll_gain, bend_gain, wall_stop), the
    same flags for every entry point that builds, runs or observes with the rule."""
    p.add_argument(
        "--gains",
        type=float,
        nargs=2,
        default=None,
        metavar=("ROLL", "BEND"),
        help="the rule's roll and bending gains, each in (0, 1] (default 1 1, the expert's: the share "
        "of the angular error one step corrects)",
    )
    p.add_argument(
        "--no-wall-stop",
        action="store_true",
        help="the rule without its wall stop on advancing, which reads the nearest wall from the depth map",
    )


def rule_options(p: argparse.ArgumentParser, args: argparse.Namespace) -> dict:
    """LabelRule keyword arguments from add_rule_options' flags (only those given); bad gains end
    in the parser's usage error."""
    from lerobot_endowam.endomotion.labels import LabelRule

    out = {} if args.gains is None else {"roll_gain": args.gains[0], "bend_gain": args.gains[1]}
    if args.no_wall_stop:
        out["wall_stop"] = False
    try:
        LabelRule(**out)
    except ValueError as e:
        p.error(f"--gains {' '.join(map(str, args.gains or ()))}: {e}")
    return out
