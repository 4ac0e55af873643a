# mgncs run-time environment. Source it (bash/zsh), do not execute it:
#     source scripts/env.sh
# Activates the repo's .venv (made by scripts/setup.sh) and exports what rclpy and the nodes need.
# Existing values of ROS_LOG_DIR, ROS_HOME and ROS_DOMAIN_ID are kept; the rest is forced.

if [ -n "${BASH_SOURCE[0]:-}" ]; then
  _mgncs_env_file="${BASH_SOURCE[0]}"
elif [ -n "${ZSH_VERSION:-}" ]; then
  # shellcheck disable=SC2296
  _mgncs_env_file="${(%):-%x}"
else
  _mgncs_env_file="$0"
fi
MGNCS_ROOT="$(cd "$(dirname "$_mgncs_env_file")/.." && pwd)"
unset _mgncs_env_file

if [ ! -x "$MGNCS_ROOT/.venv/bin/python" ]; then
  echo "[env] $MGNCS_ROOT/.venv is missing: run scripts/setup.sh (or make setup) first" >&2
  return 1 2>/dev/null || exit 1
fi

# shellcheck disable=SC1091
. "$MGNCS_ROOT/.venv/bin/activate"
export MGNCS_ROOT
export MGNCS_VENV="$MGNCS_ROOT/.venv"

# The venv is the ament prefix (lib/, share/<pkg>); nothing else sets AMENT_PREFIX_PATH and
# ament_index lookups fail without it.
export AMENT_PREFIX_PATH="$MGNCS_VENV"
export RMW_IMPLEMENTATION=rmw_fastrtps_cpp
# Never multicast out of the host. NOTE: LOCALHOST does not isolate two graphs on the same
# ROS_DOMAIN_ID on this host; tests give every test its own domain id (tests/ros/conftest.py).
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
# rclpy.init() needs a writable log dir; keep logs (and anything else ROS writes) out of ~/.ros.
export ROS_HOME="${ROS_HOME:-$MGNCS_ROOT/build/ros_home}"
export ROS_LOG_DIR="${ROS_LOG_DIR:-$MGNCS_ROOT/build/ros_log}"
mkdir -p "$ROS_HOME" "$ROS_LOG_DIR"
