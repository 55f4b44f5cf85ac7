#!/usr/bin/env bash
# The test suite as `make test` (and so CI) runs it; arguments go to pytest.
set -uo pipefail
pytest test/ "$@"
