#!/usr/bin/env bash
# The test suite as `make test` (and so CI) runs it; arguments go to pytest.
# Every tier runs in parallel (PIEZOWORM_TEST_WORKERS, default 2), a whole file to one worker;
# each worker has its own ROS domain (conftest.py). The tests marked `timing` (wall-clock
# bounds) run after, one at a time.
set -uo pipefail
# the parallel part names the files that hold timing tests: the second part collects only those
scratch=$(mktemp -d)
trap 'rm -rf "$scratch"' EXIT
timing_files="$scratch/timing_files"
pytest test/ -n "${PIEZOWORM_TEST_WORKERS:-2}" --dist loadfile --timing skip \
  --timing-files "$timing_files" "$@"
parallel=$?
# the unit tier has no timing test (test/conftest.py refuses one): no second part to collect
alone=5
unit_only=
previous=
for arg in "$@"; do
  [ "$previous" = -m ] && [ "$arg" = unit ] && unit_only=1
  previous=$arg
done
if [ -z "$unit_only" ]; then
  pytest test/ --timing only --timing-files "$timing_files" "$@"
  alone=$?
fi
# 5 = nothing selected: fine for one part, not for both
if [ "$parallel" -eq 5 ] && [ "$alone" -eq 5 ]; then exit 5; fi
[ "$parallel" -eq 5 ] && parallel=0
[ "$alone" -eq 5 ] && alone=0
exit $(( parallel != 0 ? parallel : alone ))
