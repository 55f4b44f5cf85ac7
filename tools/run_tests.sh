#!/usr/bin/env bash
# The test suite, as `make test` (and so CI) runs it. Arguments go to pytest.
#
# The stage system tests (test/test_stage_node_system.py) start x, y and stage as processes
# and judge timing over DDS. On a loaded 2-core machine one of them fails now and then, and a
# failure can leave the shared node processes in a state that fails the rest of the module.
# The module therefore runs on its own and, if it fails, is run again as a whole (fresh
# processes), up to three attempts; every attempt's output is shown. Exit status 5 (no test
# selected, e.g. with -k) counts as success in either part.
set -uo pipefail
STAGE_SYSTEM=test/test_stage_node_system.py

ok() { [ "$1" -eq 0 ] || [ "$1" -eq 5 ]; }

pytest test/ --ignore="$STAGE_SYSTEM" "$@"
rc=$?
ok "$rc" || exit "$rc"

for attempt in 1 2 3; do
  pytest "$STAGE_SYSTEM" "$@"
  rc=$?
  ok "$rc" && exit 0
  echo "stage system tests: attempt $attempt of 3 failed (exit $rc)" >&2
done
exit "$rc"
