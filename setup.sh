#!/usr/bin/env bash
# Create a virtual environment (default .venv) with a Python >= 3.11 (3.12 preferred, the tested
# one) and install the project with its test extra. Usage: bash setup.sh [VENV_DIR]
set -euo pipefail
cd "$(dirname "$0")"
VENV=${1:-.venv}
PY=${PYTHON:-}
if [ -z "$PY" ]; then
  for cand in python3.12 "$(pyenv root 2>/dev/null)/versions/3.12.1/bin/python3.12" python3.11 python3; do
    if command -v "$cand" >/dev/null 2>&1 && "$cand" -c 'import sys; assert sys.version_info >= (3, 11)' 2>/dev/null; then
      PY=$cand; break
    fi
  done
fi
[ -n "$PY" ] || { echo "error: no Python >= 3.11 found (set PYTHON=/path/to/python3.12)" >&2; exit 2; }
echo "python: $("$PY" --version) ($PY)"
rm -rf "$VENV"
"$PY" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
"$VENV/bin/python" -m pip install -q -e ".[test]"
