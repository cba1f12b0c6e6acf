#!/usr/bin/env bash
# Refresh constraints.txt, the exact versions tools/setup.sh installs: build a throwaway virtual
# environment with the newest releases pyproject.toml allows, run the test suite in it, and only
# when the suite passes write that environment's versions to constraints.txt (review the diff
# and commit it). Arguments go to pytest (default -q); the environment is removed afterwards
# unless KEEP_VENV=1. PYTHON picks the interpreter as in tools/setup.sh.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
work=$(mktemp -d "${TMPDIR:-/tmp}/mgslam-constraints.XXXXXX")
if [ "${KEEP_VENV:-0}" = 1 ]; then
    echo "refresh: the environment stays in $work/venv" >&2
else
    trap 'rm -rf "$work"' EXIT
fi
"$PY" -m venv "$work/venv"
vpy="$work/venv/bin/python"

echo "refresh: installing the newest allowed versions into $work/venv" >&2
"$vpy" -m pip install -q --upgrade pip
# torch as tools/setup.sh installs it: the pair constraints.txt pins (these builds lie on this machine)
torch_pins=$(grep -E "^torch(vision)?==" constraints.txt)
# shellcheck disable=SC2086
"$vpy" -m pip install -q $torch_pins
"$vpy" -m pip install -q --upgrade --upgrade-strategy eager -e ".[test]"

echo "refresh: running the test suite with them" >&2
if [ $# -eq 0 ]; then set -- -q; fi
if ! "$vpy" -m pytest "$@"; then
    echo "refresh: the suite failed with the newest versions; constraints.txt is unchanged" >&2
    exit 1
fi

{
    echo "# Exact versions tools/setup.sh installs (pip install -c constraints.txt): the whole"
    echo "# resolved set the test suite last passed with, $(date -u +%Y-%m-%d), Python"
    echo "# $("$vpy" -c 'import platform; print(platform.python_version(), platform.machine())')."
    echo "# Written by tools/refresh_constraints.sh; pyproject.toml keeps the compatible ranges."
    "$vpy" -m pip freeze --exclude-editable | grep -vE '^(-e |#)' | LC_ALL=C sort -f
} >"$work/constraints.txt"
mv "$work/constraints.txt" constraints.txt
echo "refresh: wrote constraints.txt ($(grep -vc '^#' constraints.txt) packages)" >&2
