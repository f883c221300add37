"""endowam-analyze: the diagnostic probes of the project's own policies and labels (lerobot_endowam.analysis).

    endowam-analyze                      # lists the tools
    endowam-analyze NAME --help          # one tool's arguments
    endowam-analyze NAME [ARGS ...]      # the same as python -m lerobot_endowam.analysis.NAME [ARGS ...]

The tools and their committed results (results/analysis/) are diagnostics, not part of the plugin's
surface: a user of the plugin builds datasets, trains, benchmarks and publishes with the other commands.
"""

from __future__ import annotations

import importlib
import sys

# name -> what it answers (each is a module lerobot_endowam.analysis.<name> with main(argv) -> int)
TOOLS = {
    "calyx_view": "where the calyces are in the view when the expert reaches the renal pelvis",
    "env_grid": "one frame per procedure for the nominal env and each zero-shot shift (docs/env_grid.png)",
    "instruction_probe": "does a policy go into the calyx its instruction names? (lerobot-eval per told calyx)",
    "label_agreement": "how far the annotator's detector noise decides the action labels",
    "landmark_order": "can the insertion depth tell the instructed target from its look-alike?",
    "localization_probe": "a checkpoint's held-out accuracy and box error per phase and annotator region",
    "onpolicy": "why a saved policy misses its target, from its own rollouts labelled by the rule",
    "perception_probe": "the annotator + rule driving on classes and depth learned from the RGB frame",
    "pixel_probe": "how well a plain CNN reads the labels off the frame (and drives, or a DAgger build)",
    "rule_closed_loop": "closed-loop success of the labelling rule (or steering by a checkpoint's region map)",
}


def usage() -> str:
    width = max(map(len, TOOLS))
    lines = [__doc__.split("\n\n")[0], "", "usage: endowam-analyze NAME [ARGS ...]", "", "tools:"]
    lines += [f"  {name:<{width}}  {what}" for name, what in TOOLS.items()]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage(), end="")
        return 0
    name = argv[0].replace("-", "_")
    if name not in TOOLS:
        print(
            f"{usage()}\nendowam-analyze: error: unknown tool {argv[0]!r}; choose one of: {', '.join(TOOLS)}",
            file=sys.stderr,
        )
        return 2
    return importlib.import_module(f"lerobot_endowam.analysis.{name}").main(argv[1:]) or 0


if __name__ == "__main__":
    raise SystemExit(main())
