#!/usr/bin/env bash
# Create or refresh the project's environment in .venv from the repo's own pinned files.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -qq --disable-pip-version-check \
    -c constraints.txt -e '.[dev]'
