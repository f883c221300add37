"""scripts/uv_args_from_pip.py: uv installs from the indexes, links, constraints and certificate pip
would use (uv reads no pip configuration), with pip's precedence."""

from __future__ import annotations

import os
import subprocess
import sys

from endowam_fixtures import REPO


def uv_args(tmp_path, conf: str, **env: str) -> list[tuple[str, str]]:
    path = tmp_path / "pip.conf"
    path.write_text(conf)
    clean = {k: v for k, v in os.environ.items() if not k.startswith("PIP_")}
    res = subprocess.run([sys.executable, str(REPO / "scripts" / "uv_args_from_pip.py")], capture_output=True,
                         text=True, env={**clean, "PIP_CONFIG_FILE": str(path), **env}, timeout=60, check=True)
    lines = res.stdout.splitlines()
    assert len(lines) % 2 == 0, lines
    return list(zip(lines[::2], lines[1::2], strict=True))


def values(pairs: list[tuple[str, str]], flag: str) -> list[str]:
    return [v for f, v in pairs if f == flag]


def test_the_settings_pip_would_install_with_reach_uv(tmp_path):
    conf = ("[global]\nindex-url = https://mirror.example/simple\nextra-index-url = file:///a file:///b\n"
            "find-links = /global-links\ncert = /certs/ca.pem\n"
            "[install]\nfind-links = /install-links\n"
            "[download]\nconstraint = /only-for-pip-download.txt\n")
    pairs = uv_args(tmp_path, conf)
    assert values(pairs, "--index-url") == ["https://mirror.example/simple"]
    assert values(pairs, "--extra-index-url") == ["file:///a", "file:///b"]  # a list, one flag each
    assert values(pairs, "--find-links") == ["/install-links"]  # [install] over [global], as pip install reads it
    assert values(pairs, "--cert") == ["/certs/ca.pem"]
    assert "/only-for-pip-download.txt" not in values(pairs, "--constraint")  # another command's section


def test_a_pip_variable_wins_over_the_file(tmp_path):
    pairs = uv_args(tmp_path, "[global]\nextra-index-url = file:///from-file\n",
                    PIP_EXTRA_INDEX_URL="file:///from-env", PIP_CONSTRAINT="/c.txt")
    assert values(pairs, "--extra-index-url") == ["file:///from-env"]
    assert values(pairs, "--constraint") == ["/c.txt"]
