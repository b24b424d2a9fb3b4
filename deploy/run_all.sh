#!/usr/bin/env bash
# Start every service of the stack as its own process on this machine, fly the scene start -> goal in real time,
# write DIR/flight.mcap and DIR/summary.json, exit 0 on success. Ctrl-C stops every process cleanly.
#   deploy/run_all.sh [--scene SCENE] [--log DIR] [--timeout S] [--backend sim|radio] [--method hf|dijkstra]
#                     [--profile mesh|router [--secrets DIR]] [--stay]
#                     [--vehicles FILE] [--mocap sim|motioncapture --mocap-type T --mocap-host H]
#   (motioncapture: poses from a motion-capture system through the bridge; docs/hardware.md)
#   (router: every service a client of one usrpwd + ACL router; with --secrets over mutual TLS)
# On first use it also builds the harmonic and Dijkstra fields of every shipped scene into fields/ (a few seconds).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/deploy/bootstrap.sh"
cd "$root"
mkdir -p fields
for scene in arena structured3d maze; do
  for method in harmonic dijkstra; do
    field="fields/$scene.$method.npz"
    if [ ! -f "$field" ] || [ "scenes/$scene.toml" -nt "$field" ]; then
      "$root/.venv/bin/hfmpc" field build "scenes/$scene.toml" --method "$method" --out "$field" 2>/dev/null
    fi
  done
done
exec "$root/.venv/bin/python" -m hfmpc.services.launch "$@"
