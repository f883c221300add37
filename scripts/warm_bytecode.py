"""Byte-compile what the commands and the tests import, by importing it once (run by
scripts/setup.sh with bytecode writing on; the .pyc files land beside the sources).

Not all 18,000 installed files (`compileall`: 1-2 min on 2 cores): in a shell with
PYTHONDONTWRITEBYTECODE set, every process would compile these imports again (an `import
lerobot...` 42 s instead of 17 s). A module of this project that does not import is an install
error (exit 1); another module's failure is a note, and it compiles when first imported.
"""

import importlib
import pkgutil
import sys

ENTRY = "lerobot_policy_endowam"  # the module LeRobot's plugin discovery imports
PACKAGES = ("lerobot_endowam", "lerobot_env_endoscope")
OURS = (ENTRY, *PACKAGES)
THEIRS = (
    "lerobot.scripts.lerobot_train",
    "lerobot.scripts.lerobot_eval",
    "lerobot.policies.act.modeling_act",
    "lerobot.policies.diffusion.modeling_diffusion",
    "lerobot.policies.pi05.modeling_pi05",
    "torch._dynamo",
    "torch._inductor.compile_fx",
    "matplotlib.pyplot",
    "pytest",
    "xdist",
    "pytest_timeout",
)


def ours() -> list[str]:
    names = list(OURS)
    for top in PACKAGES:
        package = importlib.import_module(top)
        names += [m.name for m in pkgutil.walk_packages(package.__path__, top + ".")]
    return names


def main() -> int:
    broken = []
    try:
        names = ours()
    except Exception as e:  # reported, and the set-up stops
        names, broken = [], [("the project's packages", e)]
    for name in names + list(THEIRS):
        try:
            importlib.import_module(name)
        except Exception as e:  # each failure is reported below
            if name.split(".")[0] in OURS:
                broken.append((name, e))
            else:
                print(
                    f"[setup] note: {name} does not import ({type(e).__name__}: {e}); it compiles when "
                    "first imported",
                    file=sys.stderr,
                )
    for name, e in broken:
        print(f"[setup] error: {name} does not import: {type(e).__name__}: {e}", file=sys.stderr)
    return 1 if broken else 0


if __name__ == "__main__":
    sys.exit(main())
