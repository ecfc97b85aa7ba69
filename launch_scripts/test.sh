#!/usr/bin/env bash
# README command 2: set up (idempotent) and run the test suite. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
bash launch_scripts/setup.sh
exec .venv/bin/python -m pytest -q "$@"
