#!/usr/bin/env bash
# The whole test suite: lint, types, import layering, tests. Extra arguments go to pytest.
set -uo pipefail
cd "$(dirname "$0")"
bash scripts/bootstrap.sh || exit 1
.venv/bin/ruff check . || exit 1
.venv/bin/ruff format --check . || exit 1
.venv/bin/mypy || exit 1
.venv/bin/lint-imports --no-cache || exit 1  # the layering contracts (pyproject.toml)
# One BLAS thread, as every product process has (therapy/__init__.py): set here too, since a
# test plugin may load numpy before the product's packages (golden records are bit-exact).
export OPENBLAS_NUM_THREADS="${OPENBLAS_NUM_THREADS:-1}" MKL_NUM_THREADS="${MKL_NUM_THREADS:-1}"
.venv/bin/python -m pytest "$@"
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "pytest collected no tests: failing on purpose" >&2
  exit 1
fi
exit "$rc"
