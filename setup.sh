#!/usr/bin/env bash
# The set-up alone (python run_system.py and ./test.sh run it themselves when .venv is missing or out of date):
# Python 3.11, the headless-rendering libraries, and .venv with ROS 2 Jazzy (PyPI wheels), PyTorch (CPU), MuJoCo,
# gymnasium and the four workspace packages. The steps live in bootstrap.py (standard library only: any python3).
set -euo pipefail
cd "$(dirname "$0")"
for py in python3.11 python3 python; do
  if command -v "$py" >/dev/null 2>&1; then exec "$py" bootstrap.py "$@"; fi
done
echo "set-up: error: no Python found; Python 3.11 is required: on Debian 12 / Ubuntu 22.04:" \
  "sudo apt-get install -y python3.11 python3.11-venv; elsewhere install it and set PYTHON=/path/to/python3.11" >&2
exit 2
