#!/usr/bin/env bash
# Fresh machine → running product: .venv, dependencies, then the demo service.
set -euo pipefail
cd "$(dirname "$0")"
bash scripts/bootstrap.sh
exec .venv/bin/exo serve --demo "$@"
