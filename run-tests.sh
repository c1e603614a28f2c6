#!/usr/bin/env bash
# The whole test suite: lint, types, import layering, tests. Extra arguments go to pytest.
set -uo pipefail
cd "$(dirname "$0")"
bash scripts/bootstrap.sh || exit 1
.venv/bin/ruff check . || exit 1
.venv/bin/ruff format --check . || exit 1
.venv/bin/mypy || exit 1
.venv/bin/lint-imports --no-cache || exit 1  # the layering contracts (pyproject.toml)
.venv/bin/python -m pytest "$@"
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "pytest collected no tests: failing on purpose" >&2
  exit 1
fi
exit "$rc"
