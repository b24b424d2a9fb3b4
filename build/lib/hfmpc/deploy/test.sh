#!/usr/bin/env bash
# The test command of the README: set up .venv, then run the default suite (slow benchmarks excluded).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/deploy/bootstrap.sh"
cd "$root"
exec "$root/.venv/bin/python" -m pytest "$@"
