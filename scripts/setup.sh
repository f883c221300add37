#!/usr/bin/env bash
# From a bare machine to a working .venv: find Python >= 3.12, create .venv, install the project.
set -euo pipefail
cd "$(dirname "$0")/.."

find_python() {
  for cand in python3.12 python3.13 python3; do
    if command -v "$cand" >/dev/null 2>&1 && "$cand" -c 'import sys; sys.exit(sys.version_info < (3, 12))' 2>/dev/null; then
      command -v "$cand"; return 0
    fi
  done
  # pyenv keeps interpreters that are not on PATH.
  for dir in "${PYENV_ROOT:-$HOME/.pyenv}"/versions/3.12* "${PYENV_ROOT:-$HOME/.pyenv}"/versions/3.13*; do
    if [ -x "$dir/bin/python" ]; then echo "$dir/bin/python"; return 0; fi
  done
  for cand in /usr/bin/python3.12 /usr/local/bin/python3.12; do
    if [ -x "$cand" ]; then echo "$cand"; return 0; fi
  done
  return 1
}

# uv resolves as pip does and downloads and unpacks in parallel (a fresh install on 2 cores: 43 s
# instead of pip's 2 min 27 s). It reads no pip configuration, so it gets the indexes, links,
# constraints and certificate pip would use (scripts/uv_args_from_pip.py). If uv cannot be
# installed or fails, pip installs as before.
install_project() {
  local settings
  if .venv/bin/python -m pip install --quiet "uv>=0.9,<1" >/dev/null 2>&1 \
      && settings=$(.venv/bin/python scripts/uv_args_from_pip.py); then
    local args=() cert="" flag value
    while IFS= read -r flag && IFS= read -r value; do
      if [ "$flag" = --cert ]; then cert=$value; else args+=("$flag" "$value"); fi
    done <<< "$settings"
    # pip's index semantics (every index's versions count); no download cache left behind (uv's
    # would hold another 5.7 GB) unless UV_NO_CACHE says otherwise.
    if UV_NO_CACHE=${UV_NO_CACHE:-1} SSL_CERT_FILE=${SSL_CERT_FILE:-$cert} .venv/bin/uv pip install --quiet \
        --python .venv/bin/python --index-strategy unsafe-best-match "${args[@]}" -e ".[test]"; then
      return 0
    fi
    echo "[setup] note: uv could not install the project; pip installs it instead" >&2
  fi
  .venv/bin/python -m pip install --quiet --no-compile -e ".[test]"
}

# Byte-compile what the commands and the tests import (pyc files beside the sources), not all
# 18,000 installed files (compileall: 1-2 min on 2 cores): in a shell with PYTHONDONTWRITEBYTECODE
# set, every process would compile them again (an `import lerobot...` 42 s instead of 17 s).
warm_bytecode() {
  env -u PYTHONDONTWRITEBYTECODE .venv/bin/python - <<'PY' || echo "[setup] note: the bytecode warm-up failed; Python compiles on import instead" >&2
import importlib
import pkgutil

import lerobot_endowam
import lerobot_env_endoscope

modules = ["lerobot_policy_endowam", "lerobot.scripts.lerobot_train", "lerobot.scripts.lerobot_eval",
           "lerobot.policies.act.modeling_act", "lerobot.policies.diffusion.modeling_diffusion",
           "lerobot.policies.pi05.modeling_pi05", "torch._dynamo", "torch._inductor.compile_fx",
           "matplotlib.pyplot", "pytest", "xdist", "pytest_timeout"]
for pkg in (lerobot_endowam, lerobot_env_endoscope):
    modules += [m.name for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + ".")]
for name in modules:
    importlib.import_module(name)
PY
}

if [ ! -x .venv/bin/python ]; then
  PY=$(find_python) || { echo "error: no Python >= 3.12 found (install one, e.g. 'pyenv install 3.12')" >&2; exit 1; }
  echo "[setup] creating .venv with $PY ($("$PY" --version))"
  "$PY" -m venv .venv
fi
# System libraries: EGL (Mesa) for MuJoCo's offscreen rendering on CPU-only machines, and FFmpeg so
# torchcodec (LeRobot's default video decoder) loads; PyAV bundles its own. Before the install,
# whose bytecode warm-up imports the env.
missing=()
ldconfig -p 2>/dev/null | grep -q libEGL.so.1 || missing+=(libegl1 libgl1 libgles2)
command -v ffmpeg >/dev/null 2>&1 || missing+=(ffmpeg)
if [ ${#missing[@]} -gt 0 ]; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    echo "[setup] installing ${missing[*]} (Debian packages)"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null) \
      || echo "[setup] warning: could not install ${missing[*]}" >&2
  else
    echo "[setup] warning: please install ${missing[*]} (EGL for rendering, FFmpeg for torchcodec)" >&2
  fi
fi
stamp=.venv/.installed-$(sha1sum pyproject.toml | cut -c1-12)
if [ ! -f "$stamp" ]; then
  .venv/bin/python -m pip install --quiet --upgrade pip
  install_project
  warm_bytecode
  touch "$stamp"
fi
echo "[setup] ok: $(.venv/bin/python --version), lerobot $(.venv/bin/python -c 'import importlib.metadata as m; print(m.version("lerobot"))')"
