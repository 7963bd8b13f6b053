#!/usr/bin/env bash
# CI's fast job: the vehicle runtime alone (the base install, no extras) in a fresh Python 3.10
# venv. Asserts torch stays out, records the installed size, runs the `vehicle` tests.
set -euo pipefail
cd "$(dirname "$0")/.."
repo=$PWD

is310() { [ -n "$1" ] && "$1" -c 'import sys; assert sys.version_info[:2] == (3, 10)' 2>/dev/null; }
py=${PYTHON310:-python3.10}
if ! is310 "$py"; then  # not on PATH (or a pyenv shim for another version): pyenv's own
    py=$(ls -d "${PYENV_ROOT:-$HOME/.pyenv}"/versions/3.10.*/bin/python3.10 2>/dev/null | sort -V | tail -n 1)
fi
if ! is310 "$py"; then
    echo "ci_vehicle: no Python 3.10 found (set PYTHON310 to one)" >&2
    exit 2
fi

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
venv=$work/venv
"$py" -m venv "$venv"
pip=("$venv/bin/python" -m pip install -qq --disable-pip-version-check -c "$repo/constraints.txt")
# Install from a copy of the tracked and new files: a build/ folder left in the repo by an
# earlier non-editable install would otherwise put stale modules in the venv.
mkdir "$work/src"
git ls-files -z --cached --others --exclude-standard | tar -c --null --ignore-failed-read -T - 2>/dev/null | tar -x -C "$work/src"
"${pip[@]}" "$work/src"
echo "ci_vehicle: $("$venv/bin/python" -V), base install: $(du -sh "$venv" | cut -f1) in the venv; largest:"
du -sh "$venv"/lib/python3.10/site-packages/* | sort -rh | head -n 5 | sed "s|$venv/lib/python3.10/site-packages/||"

# Leave the source tree: every import below must come from what the base install put there.
cd "$work"
unset PYTHONPATH
if "$venv/bin/python" -c 'import torch' 2>/dev/null; then
    echo "ci_vehicle: the base install can import torch: it must not (torch belongs to the profile extra)" >&2
    exit 1
fi
if bundle_error=$("$venv/bin/python" -c 'from curves import Bundle' 2>&1); then
    bundle=yes
else
    bundle=no
    echo "ci_vehicle: SKIP the bundle tests: 'from curves import Bundle' fails on the base install ($(tail -n 1 <<<"$bundle_error")); curves must import only numpy and pyarrow (issue 14)"
fi

# Test tools are not part of the runtime, so they go in after the size was taken.
"${pip[@]}" pytest hypothesis
cd "$repo"
mapfile -t files < <(grep -lE 'pytest\.mark\.vehicle' tests/test_*.py)
options=()
if [ "$bundle" = no ]; then
    # Only the vehicle tests that need neither curves nor the shared fixtures (conftest.py
    # reads the reference tables through the same import chain).
    mapfile -t files < <(grep -LE '^(from|import) (curves|formats\.(tables|bundle|profile))' "${files[@]}")
    options=(--noconftest)
fi
if [ "${#files[@]}" -eq 0 ]; then
    echo "ci_vehicle: no vehicle tests to run" >&2
    exit 1
fi
# The venv's pytest (not `python -m`), so the repo root is not on sys.path.
"$venv/bin/pytest" -q -p no:cacheprovider "${options[@]}" -m vehicle "${files[@]}"

# What a vehicle runs, from the installed commands: a bundle of the reference tables (the
# compiler's math needs only the base install), its frontier allocation; and `build`, which
# belongs to the build machines, naming the extra to install (one line, exit 2).
bundle=$work/reference.curves.zip
"$venv/bin/python" - "$repo/artifacts/reference" "$bundle" <<'PY'
import sys
from pathlib import Path

from curves.build import write_bundle
from curves.compile import Settings, compile_rows
from formats.tables import read_accuracy_table, read_config_table

ref, out = Path(sys.argv[1]), sys.argv[2]
rows = read_config_table(ref / "turbo-authors-configs.parquet").rows
rows += read_config_table(ref / "motion-configs.parquet").rows
write_bundle(out, compile_rows(rows, read_accuracy_table(ref / "reference-accuracy.csv"), Settings()), [])
PY
"$venv/bin/turbo-curves" allocate "$bundle" --bandwidth 150Mbps --rtt 20ms
set +e
"$venv/bin/turbo-curves" build --accuracy "$repo/artifacts/reference/reference-accuracy.csv" \
    -o "$work/never.curves.zip" 2> "$work/build.err"
code=$?
set -e
if [ "$code" -ne 2 ] || ! grep -q "needs the 'compile' extra" "$work/build.err" || [ -e "$work/never.curves.zip" ]; then
    echo "ci_vehicle: 'turbo-curves build' on the base install did not refuse with the compile extra (exit $code): $(cat "$work/build.err")" >&2
    exit 1
fi
echo "ci_vehicle: turbo-curves build on the base install: $(cat "$work/build.err")"
