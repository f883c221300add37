"""A non-editable install carries everything the entry points read: the wheel holds every config."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # subprocess end-to-end runs

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("pyproject.toml", "README.md", "lerobot_policy_endowam.py", "lerobot_endowam", "envs", "configs")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel built from a copy of the sources (the build writes its build/ and egg-info there)."""
    src = tmp_path_factory.mktemp("src")
    for name in SOURCES:
        path = ROOT / name
        if path.is_dir():
            shutil.copytree(
                path, src / name, symlinks=True, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info")
            )
        else:
            shutil.copy2(path, src / name)
    out = tmp_path_factory.mktemp("dist")
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(out),
            str(src),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    (found,) = out.glob("lerobot_policy_endowam-*.whl")
    return found


def test_wheel_holds_every_config_and_both_packages(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    configs = sorted(p.name for p in (ROOT / "configs").iterdir() if p.suffix in (".json", ".md"))
    assert configs and all(f"lerobot_endowam/configs/{c}" in names for c in configs), configs
    assert {
        "lerobot_policy_endowam.py",
        "lerobot_endowam/benchmark/runner.py",
        "lerobot_endowam/analysis/onpolicy.py",
        "lerobot_endowam/policies/loading.py",
        "lerobot_env_endoscope/env.py",
    } <= names


def test_wheel_installs_the_few_commands_of_the_plugin(wheel):
    """The installed console scripts are pyproject's (at most 8), the probes behind endowam-analyze."""
    import configparser

    archive = zipfile.ZipFile(wheel)
    (entry_points,) = [n for n in archive.namelist() if n.endswith(".dist-info/entry_points.txt")]
    parser = configparser.ConfigParser()
    parser.read_string(archive.read(entry_points).decode())
    scripts = dict(parser["console_scripts"])
    assert len(scripts) <= 8 and scripts["endowam-analyze"] == "lerobot_endowam.cli.endowam_analyze:main", (
        scripts
    )
    # The annotator of recorded video is a command; the learning curve runs as a module (the recipe's way).
    assert scripts["endowam-annotate"] == "lerobot_endowam.cli.endowam_annotate:main"
    assert "endowam-learning-curve" not in scripts


def test_an_installed_copy_finds_its_configs_outside_any_checkout(wheel, tmp_path):
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    probe = (
        "import sys; sys.path.insert(0, sys.argv[1]); from lerobot_endowam.benchmark import runner; "
        "print(runner.CONFIGS); print(runner.REPO)"
    )
    res = subprocess.run(
        [sys.executable, "-c", probe, str(site)], capture_output=True, text=True, cwd=tmp_path, timeout=300
    )
    assert res.returncode == 0, res.stderr[-3000:]
    configs, repo = (Path(line) for line in res.stdout.strip().splitlines()[-2:])
    assert configs == site / "lerobot_endowam" / "configs" and (configs / "endowam_small.json").is_file()
    assert repo == tmp_path  # jobs run where the installed command was called, not in site-packages
