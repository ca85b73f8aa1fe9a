#!/usr/bin/env bash
# Mutation testing of a few core modules with mutmut (3.x). Not part of CI: it takes minutes per
# module. It never touches the real tree: each module is mutated in its own copy of the committed
# tree (`git archive HEAD`, plus the working tree's tests/), outside the repository, and mutmut's
# mutants/ folder lives inside that copy.
#
# Usage:
#   scripts/mutation.sh [MODULE ...]          default: robots/icub/kinematics.py eval/metrics.py oneshot/vae.py
# Environment:
#   MUTATION_DIR      where the copies go (default: ${TMPDIR:-/tmp}/oneshot-mutation)
#   MUTATION_BUDGET   seconds per module before mutmut is stopped (default 900); what finished counts
#   MUTATION_CHILDREN parallel mutants (default: the number of cores)
#   PYTHON            the interpreter with mutmut installed (default: the repo's .venv)
#   MUTATION_MUTANTS  only these mutants (mutmut names or globs, space-separated), e.g.
#                     'robots.icub.kinematics.x_pose_*'
#
# Prints, per module: killed / survived / no tests / timeout / suspicious / not run / total and the
# score (killed + timeout) / (mutants run), and lists the surviving mutants (`mutmut show NAME` in
# the module's copy shows each one).
set -euo pipefail

repo="$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
python="${PYTHON:-$repo/.venv/bin/python}"
work="${MUTATION_DIR:-${TMPDIR:-/tmp}/oneshot-mutation}"
budget="${MUTATION_BUDGET:-900}"
children="${MUTATION_CHILDREN:-$(nproc)}"
"$python" -c "import mutmut" 2>/dev/null || { echo "mutmut is not installed for $python (pip install mutmut)" >&2; exit 2; }
case "$work" in "$repo"|"$repo"/*) echo "MUTATION_DIR must lie outside the repository" >&2; exit 2 ;; esac

# The fast tests that should catch a change in each module (mutmut runs, for each mutant, only
# those of them that call the mutated function).
tests_for() {
  case "$1" in
    robots/icub/kinematics.py)
      echo "tests/test_facts.py -k 'ikin or dh_tables or pose_points'"
      echo "tests/test_icub_kinematics.py -k 'numpy_dh or known_point or batch_shape or jacobian or elbow_wrist'" ;;
    eval/metrics.py)
      echo "tests/test_trials.py -k metrics_against_numpy"
      echo "tests/test_gradients.py -k losses_equal_the_metrics"
      echo "tests/test_semantics.py -k arm_point_nmae" ;;
    oneshot/vae.py)
      echo "tests/test_vae.py -k 'not training_learns and not metrics_rmse and not checkpoint_round_trip and not figures and not cli'" ;;
    *) echo "no test selection for $1: add one to scripts/mutation.sh" >&2; return 1 ;;
  esac
}

modules=("$@")
[ ${#modules[@]} -gt 0 ] || modules=(robots/icub/kinematics.py eval/metrics.py oneshot/vae.py)
for m in "${modules[@]}"; do
  case "$m" in
    oneshot/memory/*|oneshot/extractor/*|oneshot/io.py|oneshot/blackboard.py|robots/icub/yarp.py)
      echo "refusing to mutate $m: being edited by others (see the header of this script)" >&2; exit 2 ;;
  esac
  [ -f "$repo/$m" ] || { echo "no such module: $m" >&2; exit 2; }
done

summary=()
for m in "${modules[@]}"; do
  name="${m//\//_}"
  dir="$work/${name%.py}"
  rm -rf "$dir"
  mkdir -p "$dir"
  git -C "$repo" archive HEAD | tar -x -C "$dir"
  cp -r "$repo/tests/." "$dir/tests/"
  rm -rf "$dir/tests/__pycache__"
  # pytest arguments: each selection line is "FILE [-k EXPR]"; mutmut takes a list of words
  args=""
  ks=()
  while IFS= read -r line; do
    file="${line%% *}"
    args+="    $file"$'\n'
    if [[ "$line" == *"-k "* ]]; then
      expr="${line#*-k }"; expr="${expr#\'}"; expr="${expr%\'}"
      ks+=("$expr")
    fi
  done < <(tests_for "$m")
  # one -k for all files: the union of the selections
  kexpr=""
  if [ ${#ks[@]} -gt 0 ]; then
    kexpr="$(printf '(%s) or ' "${ks[@]}")"; kexpr="${kexpr% or }"
  fi
  {
    echo "[mutmut]"
    echo "source_paths ="
    for p in oneshot robots eval train scripts; do echo "    $p"; done
    echo "only_mutate ="
    echo "    $m"
    echo "also_copy ="
    echo "    tests"
    echo "    pyproject.toml"
    echo "pytest_add_cli_args_test_selection ="
    printf '%s' "$args"
    echo "pytest_add_cli_args ="
    echo "    -q"
    echo "    -p"
    echo "    no:cacheprovider"
    [ -n "$kexpr" ] && { echo "    -k"; echo "    $kexpr"; }
    # JAX keeps compiled functions per process: a mutant forked from a process that already ran
    # the tests would hit the original's compiled code. Each mutant gets a fresh process.
    echo "process_isolation = forkserver"
    echo "forkserver_warmup = none"
    echo "timeout_multiplier = 3.0"
    echo "timeout_constant = 60"
  } > "$dir/setup.cfg"
  echo "== $m: mutating in $dir (budget ${budget}s, $children children)"
  start=$(date +%s)
  set +e
  (cd "$dir" && MUJOCO_GL="${MUJOCO_GL:-egl}" XLA_PYTHON_CLIENT_PREALLOCATE=false \
     timeout --signal=INT --kill-after=30 "$budget" "$python" -m mutmut run --max-children "$children" \
       ${MUTATION_MUTANTS:-} \
     > "$dir/mutmut-run.log" 2>&1)
  rc=$?
  set -e
  elapsed=$(( $(date +%s) - start ))
  (cd "$dir" && "$python" -m mutmut export-cicd-stats > /dev/null 2>&1 || true)
  stats="$dir/mutants/mutmut-cicd-stats.json"
  if [ ! -f "$stats" ]; then
    echo "   mutmut wrote no results (exit $rc); the end of its log:"
    tail -20 "$dir/mutmut-run.log" | sed 's/^/   /'
    summary+=("$m: no results (exit $rc)")
    continue
  fi
  line="$("$python" - "$stats" "$m" "$elapsed" "$rc" <<'EOF'
import json, sys
s = json.load(open(sys.argv[1]))
k = {key: int(s.get(key, 0)) for key in ("killed", "survived", "timeout", "suspicious", "no_tests", "skipped", "total")}
# a mutant no test calls (no_tests) counts as surviving; a timeout as killed (the mutant hung)
checked = k["killed"] + k["survived"] + k["timeout"] + k["suspicious"] + k["no_tests"]
score = f"{100 * (k['killed'] + k['timeout']) / checked:.1f}%" if checked else "n/a"
note = "" if sys.argv[4] == "0" else " (stopped at the budget)"
print(f"{sys.argv[2]}: killed {k['killed']}, survived {k['survived']}, no tests {k['no_tests']}, timeout "
      f"{k['timeout']}, suspicious {k['suspicious']}, not run {k['total'] - checked - k['skipped']}, total {k['total']}; "
      f"score {score} of {checked} run, in {sys.argv[3]} s{note}")
EOF
)"
  echo "   $line"
  summary+=("$line")
  echo "   surviving mutants:"
  (cd "$dir" && "$python" -m mutmut results 2>/dev/null | grep -i "survived" | sed 's/^/     /' || true)
done
echo
echo "== mutation scores (mutmut $("$python" -c 'import importlib.metadata as m; print(m.version("mutmut"))'))"
printf '%s\n' "${summary[@]}"
