#!/usr/bin/env bash
# The README's demo command runs this (via `make demo`): the whole graph against the virtual rig.
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$here"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
set +u
# shellcheck disable=SC1091
source scripts/env.sh
set -u
export MPLBACKEND=Agg
exec python scripts/demo.py "$@"
