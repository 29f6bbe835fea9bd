#!/usr/bin/env bash
# The test command: the set-up if .venv is missing or out of date (./setup.sh), then lint and format check (ruff) and the whole
# pytest suite, two workers, each test on its own ROS domain.
set -euo pipefail
cd "$(dirname "$0")"
./setup.sh
PY=.venv/bin/python
# the tests also cover the sweep's Ray launcher, an optional dependency the default set-up leaves out
"$PY" -m pip install --quiet --disable-pip-version-check -r requirements-cluster.txt
"$PY" -m ruff check .
"$PY" -m ruff format --check .
"$PY" -m pytest -n 2 --timeout 600 tests "$@"
