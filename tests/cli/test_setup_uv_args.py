"""scripts/uv_args_from_pip.py: uv installs with what `pip install` would use here (uv reads no pip
configuration): pip's own parser decides precedence and empty values; a setting it cannot hand over
makes the set-up fall back to pip."""

from __future__ import annotations

import os
import subprocess
import sys

from endowam_fixtures import REPO


def run(tmp_path, conf: str, machine_conf: str = "", **env: str) -> subprocess.CompletedProcess:
    """The script with `conf` as PIP_CONFIG_FILE and `machine_conf` as the machine-wide pip.conf
    (XDG_CONFIG_DIRS/pip/pip.conf), none of the caller's PIP_* variables."""
    (tmp_path / "user.conf").write_text(conf)
    (tmp_path / "xdg" / "pip").mkdir(parents=True, exist_ok=True)
    (tmp_path / "xdg" / "pip" / "pip.conf").write_text(machine_conf)
    clean = {k: v for k, v in os.environ.items() if not k.startswith("PIP_")}
    return subprocess.run(
        [sys.executable, str(REPO / "scripts" / "uv_args_from_pip.py")],
        capture_output=True,
        text=True,
        timeout=60,
        env={
            **clean,
            "PIP_CONFIG_FILE": str(tmp_path / "user.conf"),
            "XDG_CONFIG_DIRS": str(tmp_path / "xdg"),
            **env,
        },
    )


def uv_args(tmp_path, conf: str, machine_conf: str = "", **env: str) -> list[tuple[str, str]]:
    res = run(tmp_path, conf, machine_conf, **env)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.removesuffix("\n").split("\n")
    assert len(lines) % 2 == 0, lines
    return list(zip(lines[::2], lines[1::2], strict=True))


def values(pairs: list[tuple[str, str]], flag: str) -> list[str]:
    return [v for f, v in pairs if f == flag]


def test_the_settings_pip_install_would_use_reach_uv(tmp_path):
    conf = (
        "[global]\nindex-url = https://mirror.example/simple\nextra-index-url = file:///a file:///b\n"
        "find-links = /global-links\ncert = /certs/ca.pem\ntrusted-host = mirror.example\n"
        "[install]\nfind-links = /install-links\n"
        "[download]\nconstraint = /only-for-pip-download.txt\n"
    )
    pairs = uv_args(tmp_path, conf)
    assert values(pairs, "--index-url") == ["https://mirror.example/simple"]
    assert values(pairs, "--extra-index-url") == ["file:///a", "file:///b"]  # a list, one flag each
    assert values(pairs, "--find-links") == [
        "/install-links"
    ]  # [install] over [global], as pip install reads it
    assert values(pairs, "--cert") == ["/certs/ca.pem"]
    assert values(pairs, "--allow-insecure-host") == ["mirror.example"]
    assert "/only-for-pip-download.txt" not in values(pairs, "--constraints")  # another command's section
    assert "--no-index" not in dict(pairs)


def test_pips_precedence_holds_across_files_and_variables(tmp_path):
    # A machine-wide [install] value beats a [global] one of a later file: pip orders by section first.
    pairs = uv_args(
        tmp_path,
        "[global]\nindex-url = https://later.example/simple\n",
        machine_conf="[install]\nindex-url = https://machine.example/simple\n",
    )
    assert values(pairs, "--index-url") == ["https://machine.example/simple"]
    # A variable beats the files; an empty one does not erase a file's value.
    pairs = uv_args(
        tmp_path,
        "[global]\nextra-index-url = file:///from-file\nno-index = true\n",
        PIP_CONSTRAINT="/c.txt",
        PIP_FIND_LINKS="",
    )
    assert values(pairs, "--extra-index-url") == ["file:///from-file"] and values(pairs, "--constraints") == [
        "/c.txt"
    ]
    assert ("--no-index", "true") in pairs


def test_a_setting_uv_would_not_get_sends_the_set_up_to_pip(tmp_path):
    res = run(tmp_path, "[install]\npre = true\n")
    assert res.returncode == 3 and res.stdout == "" and "'pre'" in res.stderr
