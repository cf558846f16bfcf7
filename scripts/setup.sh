#!/usr/bin/env bash
# Set up (or update) .venv/ at the repository root with tet_adaptive_ros installed in editable
# mode, plus its ROS wheels and test extras. Idempotent: run it again at any time.
#   PYTHON=python3.12 ./scripts/setup.sh    # choose the interpreter (3.11+)
# On a ROS 2 Jazzy machine use colcon and the system rclpy instead (see README).
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-python3}"

if ! command -v "$PY" >/dev/null 2>&1; then
    echo "setup.sh: $PY not found; install Python 3.11 or newer (apt-get install python3)" >&2
    exit 1
fi
if ! "$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
    echo "setup.sh: $("$PY" --version) is too old; Python 3.11 or newer is needed" >&2
    exit 1
fi

make_venv() {
    rm -rf .venv
    if ! "$PY" -m venv .venv; then
        # Debian/Ubuntu ship venv/ensurepip separately
        rm -rf .venv
        ver="$("$PY" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')"
        SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
        $SUDO apt-get update -qq
        $SUDO apt-get install -y -qq "python${ver}-venv" || $SUDO apt-get install -y -qq python3-venv
        "$PY" -m venv .venv
    fi
}

if ! .venv/bin/python -m pip --version >/dev/null 2>&1; then
    make_venv
fi

export PIP_DISABLE_PIP_VERSION_CHECK=1
.venv/bin/python -m pip install -q --upgrade pip
# setuptools < 80: colcon (and --symlink-install) break on 80+; wheel for old setuptools
.venv/bin/python -m pip install -q "setuptools<80" wheel
.venv/bin/python -m pip install -q -e ".[ros,test]"
echo "setup.sh: .venv ready ($(.venv/bin/python --version)); run .venv/bin/tet-adaptive --help"
