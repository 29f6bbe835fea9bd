#!/usr/bin/env bash
# The test command: lint (ruff) then the whole pytest suite, two workers, each test on its own ROS domain.
set -euo pipefail
cd "$(dirname "$0")"
PY=.venv/bin/python
[ -x "$PY" ] || { echo "no .venv: run ./setup.sh first" >&2; exit 2; }
"$PY" -m ruff check .
"$PY" -m pytest -n 2 --timeout 600 tests "$@"
