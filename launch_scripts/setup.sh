#!/usr/bin/env bash
# Create (or reuse) a virtual environment and install dvi-slam with its test extras, pinned by
# constraints-ci.txt. Usage: bash launch_scripts/setup.sh [VENV_DIR]   (default: .venv in the repo root)
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${1:-$repo/.venv}"
python="${PYTHON:-python3}"
if [ ! -x "$venv/bin/python" ]; then
  "$python" -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --upgrade pip
"$venv/bin/python" -m pip install --quiet -c "$repo/constraints-ci.txt" -e "$repo[test]"
echo "installed into $venv"
