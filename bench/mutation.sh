#!/usr/bin/env bash
# Mutation testing of the pure core with mutmut 3: each module against its focused, fast, ROS-free tests.
#
#   pip install --no-deps --target .extra -r bench/requirements-mutation.txt   # once, outside the shared venv
#   bench/mutation.sh [MODULE ...]      # e.g. bench/mutation.sh ccdf gail; default: all of them
#
# mutmut compiles every mutant of a module into one copy of the code (a trampoline per function), runs the
# selected tests once in this process (torch imported once), then forks one child per mutant that runs only
# the tests that reached the mutated function. One child at a time (--max-children 1: the machine is shared).
#
# Each module runs in a folder of its own, runs/mutation/<module>/, holding a copy of its package, the selected
# test files and a generated setup.cfg (mutmut reads its configuration from the current folder). The source
# tree is never modified. Per module it prints: mutants, killed, survived, equivalent (survivors listed with a
# reason in bench/mutation-equivalent.txt) and the score = killed / (mutants - equivalent).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
EXTRA="${EXTRA:-$ROOT/.extra}"
# module -> "package-dir file-inside-package test-file ..." (its focused, ROS-free tests under tests/)
declare -A MODULES=(
  [ccdf]="src/rm_discriminator/rm_discriminator experiments/ccdf.py tests/test_ccdf.py tests/test_ccdf_edges.py"
  [gail]="src/rm_discriminator/rm_discriminator core/gail.py tests/test_gail.py tests/test_gail_edges.py"
  [ppo]="src/rm_discriminator/rm_discriminator core/ppo.py tests/test_ppo.py tests/test_ppo_edges.py"
  [rollout_buffer]="src/rm_discriminator/rm_discriminator core/rollout_buffer.py tests/test_learner_node.py tests/test_rollout_buffer_edges.py"
  [convert]="src/rm_msgs_py/rm_msgs_py convert.py tests/test_msgs_convert.py tests/test_msgs_convert_edges.py"
  [lockstep]="src/rm_sim/rm_sim lockstep.py tests/test_sim_lockstep.py"
)
ORDER=(ccdf gail ppo rollout_buffer convert lockstep)
modules=("$@")
[ ${#modules[@]} -gt 0 ] || modules=("${ORDER[@]}")
export PYTHONPATH="$EXTRA:${PYTHONPATH:-}"
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1   # one thread: forking a process with an idle OpenMP pool is safe
summary=()
for m in "${modules[@]}"; do
  [ -n "${MODULES[$m]:-}" ] || { echo "unknown module '$m': expected one of ${ORDER[*]}" >&2; exit 2; }
  read -r pkgdir file test_files <<<"${MODULES[$m]}"
  pkg=$(basename "$pkgdir")
  work=runs/mutation/$m
  rm -rf "$work" && mkdir -p "$work/src" "$work/tests"
  cp -r "$pkgdir" "$work/src/$pkg"
  find "$work/src" -name __pycache__ -prune -exec rm -rf {} +
  cp tests/conftest.py "$work/tests/"
  tests=(); for t in $test_files; do [ -f "$t" ] && tests+=("$t"); done
  cp "${tests[@]}" "$work/tests/"
  {
    echo "[mutmut]"
    echo "source_paths = src"
    # a mutant gets (its tests' time + 1 s) * 2 * multiplier of CPU time: 2 keeps an endless loop to ~1 minute
    echo "timeout_multiplier = 2.0"
    echo "only_mutate = src/$pkg/$file"
    echo "pytest_add_cli_args_test_selection ="
    for t in "${tests[@]}"; do echo "    tests/$(basename "$t")"; done
    echo "pytest_add_cli_args ="
    printf '    %s\n' -p no:xdist -p no:cacheprovider -q -m "not ros"
  } >"$work/setup.cfg"
  echo "== $m: mutating $pkgdir/$file against ${tests[*]}"
  start=$(date +%s.%N)
  (cd "$work" && python -m mutmut run --max-children 1 >mutmut-run.log 2>&1) || {
    tail -n 30 "$work/mutmut-run.log"; echo "mutmut run failed for $m (log: $work/mutmut-run.log)" >&2; exit 1; }
  end=$(date +%s.%N)
  (cd "$work" && python -m mutmut results --all true) >"$work/results.txt"
  line=$(python bench/mutation_report.py "$m" "$work/results.txt" bench/mutation-equivalent.txt \
    --seconds "$(echo "$end - $start" | bc)")
  summary+=("$line")
done
echo
printf '%-15s %8s %7s %9s %11s %7s %9s\n' module mutants killed survived equivalent score "s/mutant"
printf '%s\n' "${summary[@]}"
