#!/usr/bin/env bash
# Set up (first time only) and run the SITL demo: simulated camera and laser,
# real MAVLink over UDP to the built-in fake autopilot, which judges every message.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/companion sitl "$@"
