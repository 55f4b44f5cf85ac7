#!/usr/bin/env bash
# The test suite as `make test` (and so CI) runs it; arguments go to pytest.
# Test files run in parallel (PIEZOWORM_TEST_WORKERS, default 2), a whole file to one worker so
# its module-scoped node sets stay together; each worker has its own ROS domain (conftest.py).
set -uo pipefail
pytest test/ -n "${PIEZOWORM_TEST_WORKERS:-2}" --dist loadfile "$@"
