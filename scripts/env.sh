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

# ros2cli is not on PyPI. Where it is missing, provide `ros2 run PKG EXE [ARGS]` doing exactly what
# ros2cli does (run <prefix>/lib/PKG/EXE found through the ament index) so the README's commands
# work the same here and on a bench PC with a full ROS 2 install.
if ! command -v ros2 >/dev/null 2>&1; then
  ros2() {
    if [[ "${1:-}" != run || $# -lt 3 ]]; then
      echo "ros2: only 'ros2 run PKG EXE [ARGS...]' is available in this wheel-based workspace" >&2
      return 2
    fi
    local prefix
    prefix=$(python -c "import sys; from ament_index_python.packages import get_package_prefix as p; print(p(sys.argv[1]))" "$2") || return 1
    "$prefix/lib/$2/$3" "${@:4}"
  }
fi
