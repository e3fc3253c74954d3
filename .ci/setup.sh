#!/usr/bin/env bash
# Create ./.venv (Python 3.11, no ROS needed) and install halo_ros with the ROS wheels and test tools.
set -euo pipefail
cd "$(dirname "$0")/.."
# The interpreter: $PYTHON, else the distribution's CPython 3.11 (built with PGO and LTO: the
# lock-step mission and the test suite take about 18 % less CPU on it than on a source build
# without --enable-optimizations, such as pyenv's default), else python3.11 / python3 on PATH.
PY=${PYTHON:-}
if [ -z "$PY" ]; then
  for candidate in /usr/bin/python3.11 python3.11 python3; do
    if command -v "$candidate" >/dev/null 2>&1 && "$candidate" -m venv --help >/dev/null 2>&1; then
      PY=$candidate
      break
    fi
  done
fi
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip setuptools wheel >/dev/null 2>&1 || true
.venv/bin/python -m pip install -q '.[ros,test]' 2>&1 | grep -v "is ignored: it is neither a file nor a directory" || true
# The live web page's browser test drives Debian's chromium (playwright, without its own
# browser download). Installed once, quietly, when missing and apt can (root).
if ! command -v chromium >/dev/null 2>&1 && command -v apt-get >/dev/null 2>&1 \
    && [ "$(id -u)" = 0 ]; then
  { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; } \
    >/dev/null 2>&1 || echo "setup: chromium not installed (the browser test will skip)" >&2
fi
.venv/bin/python -c "import halo_ros, rclpy, osqp, daqp, scipy, pymavlink, rosbags" \
  || { echo "setup: the venv is incomplete" >&2; exit 1; }
echo "setup: .venv ready ($(.venv/bin/python --version))"
