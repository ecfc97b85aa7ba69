#!/usr/bin/env bash
# README command 1: set up (idempotent) and run the main job: sim, observer, robot and recorder
# as separate processes with the shipped trained models, recording a bag into bags/ and
# printing the traffic and control summary. The observer is our Level C one with a robot replica
# (beta 0.1: the best of the shipped observers at few bits). Extra arguments go to `dfc run`.
set -euo pipefail
cd "$(dirname "$0")/.."
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
bash launch_scripts/setup.sh
exec .venv/bin/dfc run --episodes 5 --level C --beta 0.1 --replica "$@"
