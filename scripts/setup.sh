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

if [ ! -x .venv/bin/python ]; then
  PY=$(find_python) || { echo "error: no Python >= 3.12 found (install one, e.g. 'pyenv install 3.12')" >&2; exit 1; }
  echo "[setup] creating .venv with $PY ($("$PY" --version))"
  "$PY" -m venv .venv
fi
stamp=.venv/.installed-$(sha1sum pyproject.toml | cut -c1-12)
if [ ! -f "$stamp" ]; then
  .venv/bin/python -m pip install --quiet --upgrade pip
  # pip byte-compiles the 18,000 files it installs on one core; compileall does the same on every
  # core (a fresh set-up on 2 cores: about 3 min instead of 4 min 20-45 s).
  .venv/bin/python -m pip install --quiet --no-compile -e ".[test]"
  # A file that does not compile (some packages ship such files as test data) is left as pip
  # leaves it: Python compiles what it imports on its own.
  .venv/bin/python -m compileall -q -j 0 "$(.venv/bin/python -c 'import sysconfig; print(sysconfig.get_path("purelib"))')" >/dev/null \
    || echo "[setup] note: some installed files do not byte-compile (pip would have skipped them too)" >&2
  touch "$stamp"
fi
# System libraries: EGL (Mesa) for MuJoCo's offscreen rendering on CPU-only machines, and
# FFmpeg so torchcodec (LeRobot's default video decoder) loads; PyAV bundles its own.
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
echo "[setup] ok: $(.venv/bin/python --version), lerobot $(.venv/bin/python -c 'import importlib.metadata as m; print(m.version("lerobot"))')"
