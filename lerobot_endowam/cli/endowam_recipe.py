"""`endowam-recipe`: train a shipped model from scratch, every stage of its lineage, from one recipe file.

    endowam-recipe endowam_small_map_dagger3            # recipes/endowam_small_map_dagger3.json
    endowam-recipe endowam_small_map_dagger3 --dry-run  # every stage's exact commands, nothing run
    endowam-recipe endowam_small --work-dir outputs/recipes/mine --fast off --set bc.steps=3000

Recipes (recipes/*.json): endowam_small (behaviour cloning), endowam_small_dagger (BC on
realistic-detector labels + one DAgger iteration), endowam_small_map_dagger (region map, teacher
forcing, one DAgger iteration), endowam_small_map_dagger3 (three), act and diffusion (the baselines).
Their defaults reproduce the shipped checkpoints' lineage. It builds the datasets (endowam-build-dataset),
trains each stage (lerobot-train), draws each stage's learning curve on development seeds
(endowam-learning-curve, which runs lerobot-eval), picks the checkpoint and copies it with its
lineage (endowam_recipe.json) to the ship folder. Rerun the same command after an interruption:
every stage resumes; a stage folder without a checkpoint is refused, never deleted, and the ship
folder is never overwritten.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from lerobot_endowam.recipe import RecipeError, Runner, StageError, dry_run_lines, load, plan

INTERRUPTED = 130  # the shell's exit status of a command stopped by Ctrl-C (128 + SIGINT)


def _relative(p: argparse.ArgumentParser, flag: str, value: Path | None) -> None:
    if value is not None and value.is_absolute():
        p.error(
            f"{flag} must be relative to the working folder (it is written into the shipped train config "
            f"and lineage), got {value}"
        )


def fast_mode(choice: str, dry_run: bool, has_bfloat16) -> tuple[bool, str | None]:
    """--fast's answer (compiled blocks + bfloat16 autocast) and a note. `on` needs a CPU with
    bfloat16 arithmetic (AVX512-BF16 or AMX), where torch does not emulate it; `auto` is on there."""
    if choice == "off":
        return False, None
    hardware = has_bfloat16()
    if choice == "auto":
        return (
            hardware,
            None
            if hardware
            else "fast off: this CPU has no bfloat16 arithmetic (the stages train in float32)",
        )
    if not hardware:
        message = (
            "--fast on needs a CPU with bfloat16 arithmetic (AVX512-BF16 or AMX); this one emulates it, "
            "slower than float32: use --fast off or auto"
        )
        if not dry_run:
            raise RecipeError(message)
        return True, f"note: {message} (shown, since this is a dry run)"
    return True, None


def main(argv: list[str] | None = None, has_bfloat16=None) -> int:
    p = argparse.ArgumentParser(
        prog="endowam-recipe",
        description=__doc__.split("\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__[__doc__.index("\n") :],
    )
    p.add_argument("recipe", help="a recipe name (recipes/<name>.json) or the path to a recipe file")
    p.add_argument(
        "--work-dir",
        type=Path,
        default=None,
        help="datasets, stage folders, learning curves (default outputs/recipes/<name>)",
    )
    p.add_argument(
        "--fast",
        choices=("auto", "on", "off"),
        default="auto",
        help="compiled blocks + bfloat16 autocast for the stages the recipe marks fast: on (refused on a CPU "
        "without bfloat16 arithmetic), off (float32), auto (on where the CPU has it; default)",
    )
    p.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="STAGE.FIELD=VALUE",
        help="change one setting (repeatable): STAGE.steps=3000, STAGE.overrides.policy.device=cuda, "
        "datasets.train.episodes_per_task=4, build.num_workers=1, dev.episodes=4",
    )
    p.add_argument(
        "--ship",
        type=Path,
        default=None,
        help="where the picked checkpoint goes (default: the recipe's, else <work-dir>/ship); never "
        "overwritten",
    )
    p.add_argument(
        "--curve-out",
        type=Path,
        default=None,
        help="endowam-learning-curve's --out, <out>.json and <out>.png (default <work-dir>/learning_curve)",
    )
    p.add_argument("--dry-run", action="store_true", help="print every stage's exact commands; run nothing")
    args = p.parse_args(argv)
    for flag, value in (
        ("--work-dir", args.work_dir),
        ("--ship", args.ship),
        ("--curve-out", args.curve_out),
    ):
        _relative(p, flag, value)
    if args.curve_out is not None and args.curve_out.suffix:
        p.error(
            f"--curve-out names <out> of <out>.json and <out>.png, without a suffix; got {args.curve_out}"
        )
    if has_bfloat16 is None:
        from lerobot_endowam.precision import cpu_has_bfloat16 as has_bfloat16
    try:
        recipe = load(args.recipe, tuple(args.sets))
        work = args.work_dir or Path("outputs") / "recipes" / recipe.name
        fast, note = fast_mode(args.fast, args.dry_run, has_bfloat16)

        def make_plan():
            return plan(recipe, work, fast, args.curve_out, args.ship, has_bfloat16)

        if note:
            print(note, file=sys.stderr)
        if args.dry_run:
            print("\n".join(dry_run_lines(make_plan())))
            return 0
        invocation = shlex.join(["endowam-recipe", *(sys.argv[1:] if argv is None else argv)])
        Runner(make_plan, invocation).run()
    except RecipeError as e:
        print(f"endowam-recipe: error: {e}", file=sys.stderr)
        return 2
    except StageError as e:
        print(f"endowam-recipe: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(
            "\nendowam-recipe: interrupted; rerun the same command to resume (finished stages are kept)",
            file=sys.stderr,
        )
        return INTERRUPTED
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
