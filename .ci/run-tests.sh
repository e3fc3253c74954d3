#!/usr/bin/env bash
# Install into ./.venv and run the default test suite (slow tests excluded). Extra args go to pytest.
set -uo pipefail
cd "$(dirname "$0")/.."
bash .ci/setup.sh || exit 1
.venv/bin/python -m ruff check --isolated --line-length 100 --extend-select E501,E7,W,B,UP --target-version py311 halo_ros test || { echo "ruff: lint errors" >&2; exit 1; }
# two workers (pytest-xdist): the suite is CPU-bound. Every process/DDS test is in one of the
# xdist_groups "processes" (the demo and the node executables) and "processes_b" (bag nodes,
# the bridge, the boards' links), each run in turn by one worker, so at most two such tests wait
# on a real clock at once; the two are split by length (neither is a serial tail) and share no
# ROS domain (one per worker) or port (the board links bind port 0). The other tests spread over
# both (docs/testing.md, "Time budget"). HALO_TEST_WORKERS=0 runs it in this process.
.venv/bin/python -m pytest -ra -n "${HALO_TEST_WORKERS:-2}" --dist loadgroup "$@"
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "pytest collected no tests: failing" >&2
  exit 1
fi
exit "$rc"
