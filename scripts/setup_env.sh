#!/usr/bin/env bash
# Create, or reuse, the course environment in .venv.
#
# Three things must be true before a notebook can run: the system libraries for headless
# rendering and video are present, a Python 3.12 interpreter exists, and the pinned packages
# are installed. The script checks each and fixes what it can; it is safe to run repeatedly
# (a stamp of the project files' hash makes a second run take about a second).
set -euo pipefail
shopt -s nullglob
cd "$(dirname "$0")/.."

VENV=${COURSE_VENV:-.venv}
# Debian/Ubuntu packages: EGL + Mesa's software rasteriser for MuJoCo without a screen,
# OSMesa as the fallback renderer, FFmpeg for torchcodec and video encoding.
APT_PACKAGES=(libegl1 libgl1-mesa-dri libopengl0 libosmesa6 ffmpeg)

say() { printf '[setup] %s\n' "$*"; }
die() { printf '[setup] ERROR: %s\n' "$*" >&2; exit 1; }

install_system_packages() {
  if ! command -v dpkg-query >/dev/null 2>&1; then
    say "not a Debian/Ubuntu system: install EGL/OSMesa and FFmpeg yourself (see README, 'Other systems')"
    return
  fi
  local missing=()
  for pkg in "${APT_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
  done
  [ ${#missing[@]} -eq 0 ] && { say "system packages present"; return; }
  if [ "$(id -u)" -ne 0 ]; then
    die "missing system packages: ${missing[*]}. Run: sudo apt-get update && sudo apt-get install -y ${missing[*]}  — then run this command again."
  fi
  say "installing system packages: ${missing[*]}"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
}

find_python312() {
  local candidate
  for candidate in "${PYTHON:-}" python3.12 "$(command -v pyenv >/dev/null 2>&1 && pyenv prefix 3.12 2>/dev/null)/bin/python3.12"; do
    [ -n "$candidate" ] || continue
    if "$candidate" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))' 2>/dev/null; then
      echo "$candidate"; return
    fi
  done
  die "Python 3.12 not found. Install it (pyenv install 3.12, or conda: see README) or set PYTHON=/path/to/python3.12"
}

project_hash() {
  cat pyproject.toml plugins/*/pyproject.toml | sha256sum | cut -d' ' -f1
}

install_python_packages() {
  local stamp="$VENV/.course-stamp"
  if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$(project_hash)" ]; then
    say "environment $VENV is up to date"; return
  fi
  if [ ! -x "$VENV/bin/python" ]; then
    local python; python=$(find_python312)
    say "creating $VENV with $python"
    "$python" -m venv "$VENV"
  fi
  say "installing pinned packages into $VENV (first time: a few minutes, ~6 GB)"
  "$VENV/bin/python" -m pip install --quiet --upgrade pip
  local editables=(-e .)
  for plugin in plugins/*/pyproject.toml; do editables+=(-e "$(dirname "$plugin")"); done
  "$VENV/bin/python" -m pip install --quiet "${editables[@]}"
  project_hash > "$stamp"
}

install_system_packages
install_python_packages
say "ready: activate with 'source $VENV/bin/activate'"
