#!/usr/bin/env bash
# README command 2: set up (idempotent) and run the test suite. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
bash launch_scripts/setup.sh
# The two-host test (tests/test_two_hosts.py) drops packets with nftables inside network
# namespaces it creates; as root, install Debian's nftables if missing (else it is skipped).
if [ "$(id -u)" = 0 ] && ! command -v nft > /dev/null && command -v apt-get > /dev/null; then
    (apt-get install -y -q nftables > /dev/null 2>&1 ||
     (apt-get update -q > /dev/null 2>&1 && apt-get install -y -q nftables > /dev/null 2>&1)) ||
        echo "test.sh: could not install nftables; the two-host test will be skipped" >&2
fi
exec .venv/bin/python -m pytest -q "$@"
