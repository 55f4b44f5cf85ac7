#!/usr/bin/env bash
# The test suite as `make test` (and so CI) runs it; arguments go to pytest.
#
# The stage system tests (test/test_stage_node_system.py) are not part of it for now: they
# start x, y and stage as processes and check rates and sample counts over DDS, and on a
# loaded 2-core machine they fail now and then (a failure can also leave the shared node
# processes unable to return to holding, failing the rest of the module). Until that is
# fixed (the stage issue stays open) they run with `make test-stage-system`, which retries
# the module as a whole, with fresh processes, up to three attempts.
set -uo pipefail
STAGE_SYSTEM=test/test_stage_node_system.py

ok() { [ "$1" -eq 0 ] || [ "$1" -eq 5 ]; }   # 5: no test selected (e.g. with -k)

if [ "${1:-}" = "--stage-system" ]; then
  shift
  rc=1
  for attempt in 1 2 3; do
    pytest "$STAGE_SYSTEM" "$@"
    rc=$?
    ok "$rc" && exit 0
    echo "stage system tests: attempt $attempt of 3 failed (exit $rc)" >&2
  done
  exit "$rc"
fi

pytest test/ --ignore="$STAGE_SYSTEM" "$@"
