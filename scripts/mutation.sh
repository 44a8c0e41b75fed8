#!/usr/bin/env bash
# Mutation testing (mutmut) of the agent loader, card, storage and resume modules (and, with
# MODULES, of any other: the MRAC, the engine): how many of the bugs mutmut plants in them the
# fast tests catch. Not part of CI (tens of minutes on two
# cores); the last score and the surviving mutants are in docs/security.md.
#
#   scripts/mutation.sh                 # every module below, 2 workers
#   JOBS=1 scripts/mutation.sh          # one worker (a shared machine)
#   MODULES="baselines/rl/storage.py" TESTS="tests/test_cards.py" scripts/mutation.sh
#   MUTANTS='baselines.rl.resume.*__mutmut_*7' scripts/mutation.sh   # a sample: names ending in 7
#   MODULES="baselines/mrac.py" TESTS="tests/test_mrac.py tests/test_robust_mrac.py" \
#       MUTANTS='baselines.mrac.*__mutmut_*7' scripts/mutation.sh
#
# To add a module: append it to MODULES and the fast test files that exercise it to TESTS
# (mutmut runs, for each mutant, the tests of TESTS that call the mutated function).
# The run works in a copy of the checkout (MUTATION_DIR, default a new temporary directory), so
# that mutmut's setup.cfg and mutants/ never land in the repository; its results stay there
# (`cd $MUTATION_DIR && mutmut results`, `mutmut show <mutant>`).
set -euo pipefail

ROOT=$(cd "$(dirname "$0")/.." && pwd)
MODULES=${MODULES:-"baselines/rl/cards.py baselines/rl/checkpoint.py baselines/rl/storage.py \
baselines/rl/tensors.py baselines/rl/resume.py baselines/rl/torchrl_agent.py"}
TESTS=${TESTS:-"tests/test_cards.py tests/test_resume_state.py tests/test_torchrl_agent.py"}
JOBS=${JOBS:-2}
MUTANTS=${MUTANTS:-}  # mutant names or globs (mutmut run's arguments); empty: all
WORK=${MUTATION_DIR:-$(mktemp -d -t platoon-mutation.XXXXXX)}

command -v mutmut >/dev/null || {
    echo "error: mutmut is not installed (pip install mutmut==3.8.1)" >&2
    exit 2
}
mkdir -p "$WORK"
(cd "$ROOT" && git ls-files -co --exclude-standard -z | xargs -0 cp --parents -t "$WORK")
cd "$WORK"
# mutmut copies the packages of the mutated modules as its sources, the others as they are
SOURCES=$(for module in $MODULES; do echo "${module%%/*}"; done | sort -u)
{
    echo "[mutmut]"
    echo "source_paths ="
    for path in $SOURCES; do echo "    $path"; done
    echo "only_mutate ="
    for module in $MODULES; do echo "    $module"; done
    echo "also_copy ="
    for path in platoon_env baselines agents scripts; do
        grep -qx "$path" <<<"$SOURCES" || echo "    $path"
    done
    echo "pytest_add_cli_args_test_selection ="
    for test in $TESTS; do echo "    $test"; done
    echo "pytest_add_cli_args ="
    for arg in -p no:xdist -p no:cacheprovider -q -W ignore::UserWarning; do echo "    $arg"; done
    echo "process_isolation = forkserver"  # torch is not fork-safe
} >setup.cfg
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
start=$(date +%s)
# shellcheck disable=SC2086  # MUTANTS is a list of globs for mutmut, not for the shell
set -f
mutmut run --max-children "$JOBS" $MUTANTS >mutmut-run.log 2>&1 || {
    tail -40 mutmut-run.log >&2
    exit 1
}
set +f
mutmut results --all true >results.txt
echo "mutmut run in $WORK: $(($(date +%s) - start)) s"
for status in killed survived timeout suspicious "no tests" skipped; do
    printf '%-12s %s\n' "$status" "$(grep -c ": $status\$" results.txt || true)"
done
echo "survivors (mutmut show <name> in $WORK):"
grep ": survived$" results.txt || true
