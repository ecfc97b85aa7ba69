#!/usr/bin/env bash
# README command 1: set up (idempotent) and run the main job: sim, observer, robot and recorder
# as separate processes with the shipped trained models, recording a bag into bags/ and
# printing the traffic and control summary. Extra arguments go to `dfc run`.
set -euo pipefail
cd "$(dirname "$0")/.."
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
bash launch_scripts/setup.sh
exec .venv/bin/dfc run --episodes 5 --level C "$@"
