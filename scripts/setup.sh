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
# instead of pip's 2 min 27 s). It reads no pip configuration, so it gets what `pip install` would
# use here (scripts/uv_args_from_pip.py, through pip's own parser). Where uv cannot be installed,
# pip's configuration holds a setting that script does not map, or uv fails, pip installs.
install_project() {
  local settings
  if ! .venv/bin/python -m pip install --quiet "uv>=0.9,<1" >/dev/null 2>&1; then
    echo "[setup] note: uv could not be installed; pip installs the project (slower)" >&2
  elif ! settings=$(.venv/bin/python scripts/uv_args_from_pip.py); then
    echo "[setup] note: pip's settings could not be handed to uv; pip installs the project (slower)" >&2
  else
    local args=() env_vars=(UV_NO_CACHE="${UV_NO_CACHE:-1}") flag value
    while IFS= read -r flag && IFS= read -r value; do
      case "$flag" in
        --cert) env_vars+=(SSL_CERT_FILE="$value") ;;  # pip's certificate, as pip would use it
        --no-index) args+=("$flag") ;;
        *) args+=("$flag" "$value") ;;
      esac
    done <<< "$settings"
    # pip's index semantics (every index's versions count); no download cache left behind (uv's
    # would hold another 5.7 GB) unless UV_NO_CACHE=0.
    if env "${env_vars[@]}" .venv/bin/uv pip install --quiet --python .venv/bin/python \
        --index-strategy unsafe-best-match "${args[@]}" -e ".[test]"; then
      return 0
    fi
    echo "[setup] note: uv could not install the project; pip installs it instead" >&2
  fi
  .venv/bin/python -m pip install --quiet --no-compile -e ".[test]"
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
  # What the commands and tests import, byte-compiled (scripts/warm_bytecode.py); a module of
  # this project that does not import stops the set-up here, before the stamp.
  env -u PYTHONDONTWRITEBYTECODE .venv/bin/python scripts/warm_bytecode.py
  touch "$stamp"
fi
echo "[setup] ok: $(.venv/bin/python --version), lerobot $(.venv/bin/python -c 'import importlib.metadata as m; print(m.version("lerobot"))')"
