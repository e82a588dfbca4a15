#!/usr/bin/env bash
# Refresh constraints.txt: install dms-ray[dev] into a fresh virtual environment with only
# pyproject.toml's ranges (today's newest releases within them), run the test suite there, and
# only if it passes write those exact versions to constraints.txt. Commit the result.
#   bash scripts/refresh-constraints.sh            # install, test, pin (about 20 minutes)
#   bash scripts/refresh-constraints.sh --no-test  # install and pin without the suite
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
VENV=.venv-refresh
rm -rf "$VENV"
"$PY" -m venv "$VENV"
"$VENV/bin/pip" install -q --upgrade pip
"$VENV/bin/pip" install -q "torch==2.13.0"  # the CPU build on this machine's disk
"$VENV/bin/pip" install -q -e ".[dev]"
"$VENV/bin/pip" check
if [ "${1:-}" != "--no-test" ]; then
  "$VENV/bin/python" -m pytest -q
fi
{
  echo "# The exact versions the test suite last passed with (CI and the quick start install with"
  echo "# them; pyproject.toml keeps ranges for other environments). Written by"
  echo "# scripts/refresh-constraints.sh on $(date -u +%Y-%m-%d); local version labels (+cpu) dropped."
  "$VENV/bin/pip" freeze --exclude-editable | sed -E 's/\+[A-Za-z0-9.]+$//' | sort -f
} > constraints.txt
rm -rf "$VENV"
echo "constraints.txt: $(grep -vc '^#' constraints.txt) pins"
