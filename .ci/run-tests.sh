#!/usr/bin/env bash
# Install into ./.venv and run the default test suite (slow tests excluded). Extra args go to pytest.
set -uo pipefail
cd "$(dirname "$0")/.."
bash .ci/setup.sh || exit 1
.venv/bin/python -m ruff check --isolated --line-length 100 --extend-select E501,E7,W,B,UP --target-version py311 halo_ros test || { echo "ruff: lint errors" >&2; exit 1; }
# two workers (pytest-xdist): the suite is CPU-bound. Every process/DDS test is in the
# xdist_group "processes", which one worker runs in turn (none competes with another for the CPU
# while it waits on a real clock); the other tests spread over both. HALO_TEST_WORKERS=0 runs
# it in this process.
.venv/bin/python -m pytest -ra -n "${HALO_TEST_WORKERS:-2}" --dist loadgroup "$@"
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "pytest collected no tests: failing" >&2
  exit 1
fi
exit "$rc"
