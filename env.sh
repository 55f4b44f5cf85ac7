# Source from bash:  source env.sh   (from any directory; works under set -u)
# Gives a working shell: the .venv, the ROS underlay paths (the venv prefix),
# the colcon overlay install/setup.bash (if built), the package's executables on PATH
# and DDS on loopback UDP only: the package's Fast DDS profile, unless this shell names a
# profile (FASTRTPS_DEFAULT_PROFILES_FILE) or a discovery range of its own (docs/network.md).
_pw_root="$(cd "$(dirname "${BASH_SOURCE[0]:-$0}")" && pwd)"
if [ ! -x "$_pw_root/.venv/bin/python" ]; then
  echo "env.sh: $_pw_root/.venv missing; run 'make setup' first" >&2
else
  # shellcheck disable=SC1091
  VIRTUAL_ENV_DISABLE_PROMPT="${VIRTUAL_ENV_DISABLE_PROMPT:-1}" . "$_pw_root/.venv/bin/activate"
  _pw_prefix="$_pw_root/.venv"
  case ":${AMENT_PREFIX_PATH:-}:" in
    *":$_pw_prefix:"*) ;;
    *) export AMENT_PREFIX_PATH="$_pw_prefix${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}" ;;
  esac
  case ":${CMAKE_PREFIX_PATH:-}:" in
    *":$_pw_prefix:"*) ;;
    *) export CMAKE_PREFIX_PATH="$_pw_prefix${CMAKE_PREFIX_PATH:+:$CMAKE_PREFIX_PATH}" ;;
  esac
  if [ -f "$_pw_root/install/setup.bash" ]; then
    # colcon's setup scripts read unset variables; relax -u while sourcing.
    case $- in *u*) _pw_u=1; set +u ;; *) _pw_u=0 ;; esac
    # shellcheck disable=SC1091
    . "$_pw_root/install/setup.bash"
    if [ "$_pw_u" = 1 ]; then set -u; fi
    unset _pw_u
  fi
  # the package's executables (axis_node, stage_node, piezoworm_bench), where `ros2 run`
  # looks for them: the PyPI wheels have no ros2 command line
  _pw_bin="$_pw_root/install/piezoworm_ros/lib/piezoworm_ros"
  if [ -d "$_pw_bin" ]; then
    case ":$PATH:" in
      *":$_pw_bin:"*) ;;
      *) export PATH="$_pw_bin:$PATH" ;;
    esac
  fi
  unset _pw_bin
  unset _pw_prefix
fi
if [ -z "${FASTRTPS_DEFAULT_PROFILES_FILE:-}" ]; then
  _pw_profile="$_pw_root/install/piezoworm_ros/share/piezoworm_ros/config/fastdds_loopback.xml"
  [ -f "$_pw_profile" ] || _pw_profile="$_pw_root/config/fastdds_loopback.xml"
  export FASTRTPS_DEFAULT_PROFILES_FILE="$_pw_profile"
  unset _pw_profile
fi
# SYSTEM_DEFAULT: rmw_fastrtps leaves the transports to the profile (LOCALHOST would add
# shared memory)
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-SYSTEM_DEFAULT}"
unset _pw_root
