#!/usr/bin/env bash
# Creates .venv in the repo root and installs the project with its dev tools (idempotent).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.exoclinic-installed
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e '.[dev]'
  echo "$want" > "$stamp"
fi
# Front-end libraries come from npm (never pasted into the repo).
if [ -f frontend_static/package.json ] && command -v npm >/dev/null 2>&1; then
  lockstamp=frontend_static/node_modules/.exoclinic-installed
  lwant=$(sha256sum frontend_static/package.json | cut -d' ' -f1)
  if [ ! -f "$lockstamp" ] || [ "$(cat "$lockstamp")" != "$lwant" ]; then
    (cd frontend_static && npm install --no-audit --no-fund --silent)
    echo "$lwant" > "$lockstamp"
  fi
fi
# The compiled control tick (sim/compiled_tick.py): built now, not in the first session.
.venv/bin/python -m sim.compiled_tick
