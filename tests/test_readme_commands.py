"""Every command in the README's code blocks runs as written: the command exists, its flags are
flags it knows, and the files it names exist in a fresh clone."""

import dataclasses
import re
import shlex
import subprocess
import sys
import tomllib
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
SKIP = ("git", "source", "pip")  # set-up lines a user adapts; they name no file of ours


def readme_commands(path: Path = ROOT / "README.md") -> list[list[str]]:
    """The commands of the ```bash blocks, continuation lines joined, comments dropped."""
    commands = []
    for block in re.findall(r"```bash\n(.*?)```", path.read_text(), re.S):
        for line in block.replace("\\\n", " ").splitlines():
            words = shlex.split(line, comments=True)
            if words and words[0] not in SKIP:
                commands.append(words)
    return commands


COMMANDS = readme_commands()


def _flags(words: list[str]) -> list[str]:
    return [w.split("=", 1)[0] for w in words if w.startswith("--")]


REPO_DIRS = ("checkpoints/", "configs/", "recipes/", "results/", "docs/")


def _local(value: str) -> bool:
    """A path inside the checkout that a fresh clone holds (not a placeholder, a Hub id or an output)."""
    return "<" not in value and value.startswith(REPO_DIRS)


@cache
def _help(*command: str) -> str:
    run = subprocess.run([*command, "--help"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, f"{' '.join(command)} --help failed:\n{run.stderr[-2000:]}"
    return run.stdout


def _fields(cls) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)}


def test_the_readme_has_commands():
    names = {c[0] for c in COMMANDS}
    assert {"./scripts/demo.sh", "./scripts/test.sh", "lerobot-eval", "lerobot-train"} <= names


@pytest.mark.parametrize(
    "words", [c for c in COMMANDS if c[0].startswith("./")], ids=lambda c: " ".join(c)[:60]
)
def test_scripts_exist(words):
    script = ROOT / words[0]
    assert script.is_file() and script.stat().st_mode & 0o111, f"{words[0]} is not an executable script"


def check_ours(words: list[str]) -> None:
    """An endowam-* console script or `python -m <module>`: it exists, knows the flags, the files exist."""
    if words[0] == "python":
        command = (sys.executable, "-m", words[2])
        rest = words[3:]
    else:
        assert words[0] in SCRIPTS, f"{words[0]} is not a console script of pyproject.toml"
        command = (str(BIN / words[0]),)
        rest = words[1:]
    if rest and not rest[0].startswith("-") and words[0] in ("endowam-analyze", "endowam-annotate"):
        command, rest = (*command, rest[0]), rest[1:]  # a sub-command
    text = _help(*command)
    for flag in _flags(rest):
        assert re.search(rf"(^|[\s\[,]){re.escape(flag)}\b", text), f"{' '.join(command)} has no flag {flag}"
    for word in rest:
        value = word.split("=", 1)[-1]
        if _local(value):
            assert (ROOT / value).exists(), f"{word}: {value} does not exist in the checkout"


def check_lerobot(words: list[str]) -> None:
    """lerobot-train / lerobot-eval: every --key is an option of its pipeline config (--env.* and
    --policy.* of this plugin's configs), and the config or checkpoint it names exists."""
    from lerobot.configs.eval import EvalPipelineConfig
    from lerobot.configs.train import TrainPipelineConfig

    import lerobot_policy_endowam  # noqa: F401  (registers the env and policies, as LeRobot's discovery does)
    from lerobot_endowam.policies.endowam.configuration_endowam import EndoWAMConfig
    from lerobot_endowam.policies.lumen_servo.configuration_lumen_servo import LumenServoConfig
    from lerobot_env_endoscope.config import EndoscopeEnvConfig

    pipeline = {"lerobot-train": TrainPipelineConfig, "lerobot-eval": EvalPipelineConfig}[words[0]]
    nested = {
        "env": _fields(EndoscopeEnvConfig) | {"type"},
        "policy": _fields(EndoWAMConfig) | _fields(LumenServoConfig) | {"path", "type"},
    }
    for flag in _flags(words[1:]):
        key = flag[2:]
        top, _, sub = key.partition(".")
        if top in ("config_path",):
            continue
        assert top in _fields(pipeline), f"{words[0]} has no option --{top}"
        if sub and top in nested:
            assert sub in nested[top], f"{words[0]}: --{top}.{sub} is not a field of the {top} config"
        elif sub:
            inner = {f.name: f.type for f in dataclasses.fields(pipeline)}[top]
            if dataclasses.is_dataclass(inner):
                assert sub.split(".")[0] in _fields(inner), f"{words[0]}: --{top}.{sub} is unknown"
    for word in words[1:]:
        key, _, value = word.partition("=")
        if key in ("--config_path", "--policy.path") and _local(value):
            assert (ROOT / value).exists(), f"{word}: {value} does not exist in the checkout"


OURS = [c for c in COMMANDS if c[0].startswith("endowam-") or c[:2] == ["python", "-m"]]
LEROBOT = [c for c in COMMANDS if c[0].startswith("lerobot-")]


@pytest.mark.parametrize("words", OURS, ids=lambda c: " ".join(c)[:60])
def test_our_commands_know_their_flags_and_files(words):
    check_ours(words)


@pytest.mark.parametrize("words", LEROBOT, ids=lambda c: " ".join(c)[:60])
def test_lerobot_commands_know_their_flags_and_files(words):
    check_lerobot(words)


@pytest.mark.parametrize(
    "words",
    [
        ["endowam-expert", "--task", "ercp", "--bogus-flag", "1"],
        ["endowam-no-such-command"],
        ["lerobot-eval", "--policy.path=checkpoints/no_such_checkpoint", "--env.type=endoscope"],
        ["lerobot-eval", "--policy.path=checkpoints/endowam_small", "--env.no_such_field=1"],
        ["lerobot-train", "--config_path=configs/endowam_small.json", "--no_such_option=1"],
    ],
)
def test_the_checks_catch_a_wrong_command(words):
    with pytest.raises(AssertionError):
        (check_lerobot if words[0].startswith("lerobot-") else check_ours)(words)


def test_the_docs_links_lead_somewhere():
    pages = [
        ROOT / "README.md",
        ROOT / "CONTRIBUTING.md",
        ROOT / "configs/README.md",
        *(ROOT / "docs").glob("*.md"),
    ]
    broken = []
    for page in pages:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text()):
            if (
                not target.startswith(("http://", "https://", "mailto:"))
                and not (page.parent / target).exists()
            ):
                broken.append(f"{page.relative_to(ROOT)}: {target}")
    assert not broken, "links to nothing:\n" + "\n".join(broken)
