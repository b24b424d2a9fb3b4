#!/usr/bin/env bash
# The test command of the README: set up .venv, then run the default suite (slow benchmarks excluded). Without
# arguments, in two tiers: the unit tests on two workers (no processes, no timing), then the process-level tests
# one at a time (real processes on loopback, real-time scheduling: they must not share the cores with a second
# worker). With arguments, one pytest run of exactly those.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/deploy/bootstrap.sh"
cd "$root"
# The suite starts hundreds of Python processes: let them cache their bytecode even where the environment says not
# to (container images often set PYTHONDONTWRITEBYTECODE), rather than compile every module at every start.
unset PYTHONDONTWRITEBYTECODE
if [ "$#" -gt 0 ]; then
    exec "$root/.venv/bin/python" -m pytest "$@"
fi
"$root/.venv/bin/python" -m pytest -n 2 --dist loadfile -m "not slow and not process"
exec "$root/.venv/bin/python" -m pytest -m "process and not slow"
