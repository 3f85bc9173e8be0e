# Source this file (bash) to use the flapwing workspace: `source scripts/env.sh`.
# It activates the venv with the ROS 2 wheels and overlays the colcon install space.
#
# DDS discovery: LOCALHOST by default, so no discovery traffic leaves this machine. On a bench
# with several PCs, widen it deliberately after sourcing, e.g.
#   export ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET      # or keep LOCALHOST and list ROS_STATIC_PEERS
# and pick a lab-wide ROS_DOMAIN_ID.
_fw_root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
export ROS_AUTOMATIC_DISCOVERY_RANGE=${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}
export ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-0}
export RMW_IMPLEMENTATION=${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}
# shellcheck disable=SC1091
source "$_fw_root/.venv/bin/activate"
export AMENT_PREFIX_PATH="$_fw_root/.venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
if [[ -f "$_fw_root/install/setup.bash" ]]; then
  # shellcheck disable=SC1091
  source "$_fw_root/install/setup.bash"
fi
unset _fw_root

# ros2cli is not on PyPI. Where no `ros2` executable exists (the wheel-only install), `ros2` runs
# the project's implementation of the subset bench engineers type (flapwing_rig/cli: run, pkg,
# node, topic, param, service, lifecycle, bag, launch; ros2cli's flags and output layout; README
# "Working interactively"). On a PC with ROS 2 from apt the real ros2cli is used, untouched.
if ! command -v ros2 >/dev/null 2>&1 || [[ "$(type -t ros2)" == function ]]; then
  ros2() {
    python -m flapwing_rig.cli "$@"
  }
fi
