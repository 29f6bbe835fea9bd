#!/usr/bin/env bash
# Mutation testing of the pure core with cosmic-ray: each module against its focused, fast, ROS-free tests.
#
#   pip install --target .extra -r bench/requirements-mutation.txt     # once, outside the shared venv
#   bench/mutation.sh [MODULE ...]      # e.g. bench/mutation.sh ccdf gail; default: all of them
#
# Writes runs/mutation/<module>.{toml,sqlite} and prints cosmic-ray's report (score and surviving mutants).
# CPU heavy (one pytest run per mutant): run it on an idle machine. cosmic-ray mutates the file in place and
# restores it after each mutant; check `git status` if a run was killed.
set -euo pipefail
cd "$(dirname "$0")/.."
EXTRA="${EXTRA:-$PWD/.extra}"
declare -A SRC=(
  [ccdf]=src/rm_discriminator/rm_discriminator/ccdf.py
  [gail]=src/rm_discriminator/rm_discriminator/gail.py
  [ppo]=src/rm_discriminator/rm_discriminator/ppo.py
  [rollout_buffer]=src/rm_discriminator/rm_discriminator/rollout_buffer.py
  [convert]=src/rm_msgs_py/rm_msgs_py/convert.py
)
declare -A TESTS=(
  [ccdf]=tests/test_ccdf.py
  [gail]=tests/test_gail.py
  [ppo]=tests/test_ppo.py
  [rollout_buffer]=tests/test_learner_node.py
  [convert]=tests/test_msgs_convert.py
)
modules=("$@")
[ ${#modules[@]} -gt 0 ] || modules=(ccdf gail ppo rollout_buffer convert)
mkdir -p runs/mutation
for m in "${modules[@]}"; do
  cfg=runs/mutation/$m.toml db=runs/mutation/$m.sqlite
  cat >"$cfg" <<TOML
[cosmic-ray]
module-path = "${SRC[$m]}"
timeout = 300.0
excluded-modules = []
test-command = "env PYTHONPATH=$PYTHONPATH python -m pytest -p no:xdist -x -q -m 'not ros' ${TESTS[$m]}"

[cosmic-ray.distributor]
name = "local"
TOML
  PYTHONPATH="$EXTRA:$PYTHONPATH" "$EXTRA/bin/cosmic-ray" init "$cfg" "$db"
  PYTHONPATH="$EXTRA:$PYTHONPATH" "$EXTRA/bin/cosmic-ray" baseline "$cfg"
  PYTHONPATH="$EXTRA:$PYTHONPATH" "$EXTRA/bin/cosmic-ray" exec "$cfg" "$db"
  echo "== $m"
  PYTHONPATH="$EXTRA:$PYTHONPATH" "$EXTRA/bin/cr-report" "$db" --show-pending | tail -n 40
done
