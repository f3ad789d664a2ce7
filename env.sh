# shellcheck shell=bash
# flexarm environment for the bare machine (no ROS 2 distribution): `source env.sh` from bash.
#
# - activates .venv (rclpy and the other ROS 2 wheels live there),
# - sources install/local_setup.bash (colcon's isolated install tree of this workspace;
#   install/setup.bash is NOT used: it does not chain the venv),
# - keeps the venv on AMENT_PREFIX_PATH and CMAKE_PREFIX_PATH (ament_index look-ups of the
#   wheel packages, and colcon builds from this shell),
# - puts install/<pkg>/lib/<pkg> on PATH for the ament_python packages (plant, observer,
#   flexarm, recorder),
# - defaults ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and OPENBLAS_NUM_THREADS=1 (a caller's
#   value wins).
# Safe under `set -euo pipefail` in the calling shell: the options are saved, relaxed while
# the (not set -u safe) colcon and venv scripts run, and restored. Sourcing twice is harmless.

if [ -z "${BASH_VERSION:-}" ]; then
    echo "env.sh: source this file from bash" >&2
    return 1 2>/dev/null || exit 1
fi

_flexarm_root="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"

if [ ! -x "$_flexarm_root/.venv/bin/python" ]; then
    echo "env.sh: no $_flexarm_root/.venv; run 'make setup' first" >&2
    unset _flexarm_root
    return 1
fi

# Save errexit/nounset/pipefail here, in this shell ($(set +o) would run in a subshell, where
# bash drops errexit), relax them while third-party scripts run, restore them at the end.
_flexarm_opt_e=; _flexarm_opt_u=; _flexarm_opt_p=
case $- in *e*) _flexarm_opt_e=1 ;; esac
case $- in *u*) _flexarm_opt_u=1 ;; esac
if shopt -qo pipefail; then _flexarm_opt_p=1; fi
set +e +u +o pipefail

# shellcheck disable=SC1091
source "$_flexarm_root/.venv/bin/activate"

if [ -f "$_flexarm_root/install/local_setup.bash" ]; then
    unset COLCON_CURRENT_PREFIX  # let local_setup.bash find its own prefix
    # shellcheck disable=SC1091
    source "$_flexarm_root/install/local_setup.bash"
else
    echo "env.sh: warning: $_flexarm_root/install not built yet; run 'make setup'" >&2
fi

# Append $2 to the :-list named $1 unless it is already there.
_flexarm_append() {
    local cur="${!1:-}"
    case ":$cur:" in
        *":$2:"*) ;;
        *) export "$1=${cur:+$cur:}$2" ;;
    esac
}
# Prepend $2 to the :-list named $1 unless it is already there.
_flexarm_prepend() {
    local cur="${!1:-}"
    case ":$cur:" in
        *":$2:"*) ;;
        *) export "$1=$2${cur:+:$cur}" ;;
    esac
}

_flexarm_append AMENT_PREFIX_PATH "$VIRTUAL_ENV"
_flexarm_append CMAKE_PREFIX_PATH "$VIRTUAL_ENV"
for _flexarm_pkg in flexarm_plant flexarm_observer flexarm_bringup; do
    if [ -d "$_flexarm_root/install/$_flexarm_pkg/lib/$_flexarm_pkg" ]; then
        _flexarm_prepend PATH "$_flexarm_root/install/$_flexarm_pkg/lib/$_flexarm_pkg"
    fi
done

# No empty entries (an empty entry means the current directory to the dynamic loader).
if [ -n "${LD_LIBRARY_PATH:-}" ]; then
    LD_LIBRARY_PATH="$(printf '%s' "$LD_LIBRARY_PATH" | tr -s ':' | sed -e 's/^://' -e 's/:$//')"
    export LD_LIBRARY_PATH
fi

export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export OPENBLAS_NUM_THREADS="${OPENBLAS_NUM_THREADS:-1}"

unset -f _flexarm_append _flexarm_prepend
unset _flexarm_pkg _flexarm_root
if [ -n "$_flexarm_opt_p" ]; then set -o pipefail; fi
if [ -n "$_flexarm_opt_u" ]; then set -u; fi
if [ -n "$_flexarm_opt_e" ]; then set -e; fi
unset _flexarm_opt_e _flexarm_opt_u _flexarm_opt_p
