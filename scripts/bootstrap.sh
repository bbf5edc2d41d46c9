#!/usr/bin/env bash
# Creates .venv with a Python >= 3.12 and installs mulsa_drake (editable, with dev
# extras). Idempotent: re-running skips the install when pyproject.toml is unchanged.
# Finds Python on PATH first (python3.13, python3.12, python3), then under pyenv.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
venv="$root/.venv"

is_ok() {  # prints the interpreter if it is Python >= 3.12
  "$1" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' >/dev/null 2>&1 && echo "$1"
}

find_python() {
  local c
  for c in "${MULSA_PYTHON:-}" python3.13 python3.12 python3; do
    [ -n "$c" ] || continue
    if command -v "$c" >/dev/null 2>&1 && is_ok "$(command -v "$c")"; then return 0; fi
  done
  local pyroot="${PYENV_ROOT:-}"
  if [ -z "$pyroot" ] && command -v pyenv >/dev/null 2>&1; then pyroot="$(pyenv root)"; fi
  [ -n "$pyroot" ] || pyroot="$HOME/.pyenv"
  for c in $(ls -d "$pyroot"/versions/3.1[2-9]* 2>/dev/null | sort -V -r); do
    if [ -x "$c/bin/python" ] && is_ok "$c/bin/python"; then return 0; fi
  done
  return 1
}

if [ ! -x "$venv/bin/python" ] || ! is_ok "$venv/bin/python" >/dev/null; then
  if ! py="$(find_python)"; then
    echo "bootstrap: no Python >= 3.12 found (drake 1.58 needs it)." >&2
    echo "  Install one, e.g. 'pyenv install 3.12' or 'apt-get install python3.12 python3.12-venv'," >&2
    echo "  or point MULSA_PYTHON at an interpreter, then re-run this script." >&2
    exit 1
  fi
  echo "bootstrap: creating .venv with $py ($("$py" --version))" >&2
  rm -rf "$venv"
  "$py" -m venv "$venv"
fi

stamp="$venv/.mulsa_installed"
want="$(cat pyproject.toml | sha256sum | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "bootstrap: installing mulsa_drake and its dependencies (drake, torch, ...)" >&2
  "$venv/bin/python" -m pip install --upgrade pip >/dev/null
  "$venv/bin/python" -m pip install -e ".[dev]"
  echo "$want" > "$stamp"
fi

# gperftools' tcmalloc for the worker processes (mulsa_drake.parallel; 9-24 % less CPU here,
# bit-identical results). Fetched once; without it everything runs on the system malloc.
if [ ! -f "$venv/lib/mulsa_native/libtcmalloc_minimal.so.4" ]; then
  "$venv/bin/python" scripts/fetch_tcmalloc.py "$venv/lib/mulsa_native" || true
fi
