#!/usr/bin/env bash
# Mutation testing of the motion path with mutmut 3 (issues 5 and 18), without touching the repo's config files.
#
#   bash benchmarks/mutation.sh [TARGET] [NAME ...]   # TARGET: safety (default), coordinator, valve, estimator,
#                                                     # kinematics, codec, core, adaptation, learned; NAMEs: only
#                                                     # these (fnmatch patterns)
#   MUTATION_SCALE=0.25 bash benchmarks/mutation.sh   # fewer hypothesis examples per test run (faster)
#   MUTATION_SEED="DIR ..." bash benchmarks/mutation.sh core
#       # start from the verdicts of earlier runs of this target (their results directories; a later one's verdict
#       # wins): a mutant of a function unchanged since keeps its killed verdict, every other mutant (survivors,
#       # timeouts, new or changed functions, not reached) is run
#
# Each target names the module(s) mutated and the tests run against the mutants (the selection that makes
# one run practical on a 2-core machine); results go to $MUTATION_DIR (default /tmp/lp19-mutation-TARGET).
#
# mutmut 3 takes its settings only from [tool.mutmut] in pyproject.toml or [mutmut] in setup.cfg, never from
# the command line. So this script copies what the tests need (gateway/, dbc/, sim/, verification/, the
# relevant tests) into a scratch directory, writes a setup.cfg with the [mutmut] section there, and runs mutmut
# in that copy. The repository is only read. mutmut runs under nice -n 15 with at most 2 children
# (MUTATION_CHILDREN): the machine is shared.
#
# Needs: pip install -e '.[mutation]' (mutmut 3.x) into .venv.
set -euo pipefail
REPO="$(cd "$(dirname "$0")/.." && pwd)"
TARGET=safety
case "${1:-}" in
    safety|coordinator|valve|estimator|kinematics|codec|core|adaptation|learned) TARGET="$1"; shift ;;
esac
# MUTATE: globs for only_mutate; TESTS: the pytest selection run against each mutant (files are copied).
case "$TARGET" in
    safety)
        # the cycle properties of test_properties.py go through the whole core: one run would take a minute
        MUTATE="gateway/safety.py"
        TESTS="tests/test_safety.py tests/test_safety_coverage.py tests/test_safety_network.py tests/test_safety_latches.py
tests/test_properties.py::test_supervisor_invariants_hold_for_any_inputs_and_limits
tests/test_properties.py::test_integrity_counter_matches_a_reference_model
tests/test_properties.py::test_timeouts_trip_exactly_above_their_limit" ;;
    coordinator)
        # test_closed_loop.py's sessions (the whole bench) would make each run take ~30 s
        MUTATE="gateway/coordinator.py"
        TESTS="tests/test_coordinator.py tests/test_coordinator_behaviour.py" ;;
    valve)
        MUTATE="gateway/valve.py gateway/actuators.py"
        TESTS="tests/test_coordinator.py tests/test_valve_behaviour.py" ;;
    estimator)
        MUTATE="gateway/estimator.py"
        TESTS="tests/test_estimator.py tests/test_estimator_behaviour.py" ;;
    kinematics)
        MUTATE="gateway/kinematics/*"
        TESTS="tests/test_kinematics.py tests/test_kinematics_scalar.py tests/test_geometry.py tests/test_modes.py
tests/test_motion.py tests/test_kinematics_behaviour.py" ;;
    codec)
        MUTATE="gateway/codec.py gateway/frames.py gateway/integrity.py gateway/layout.py"
        TESTS="tests/test_codec.py tests/test_codec_behaviour.py tests/test_valve_profile_behaviour.py" ;;
    adaptation)
        # the learner's own tests (synthetic rods, the rig on the simulated machine, the learned file) and the
        # learned check's (learned_check, learned_rule and the rules they share with the learner)
        MUTATE="gateway/adaptation.py gateway/learned.py"
        TESTS="tests/test_adaptation.py tests/test_learned_check.py" ;;
    learned)
        # the learned check (issue 11): its functions in adaptation.py and core.py, against its own tests; run
        # it with the names of those functions (see docs/verification.md), the other mutants are other targets'
        MUTATE="gateway/adaptation.py gateway/core.py"
        TESTS="tests/test_learned_check.py tests/test_core_behaviour.py tests/test_adaptation.py" ;;
    core)
        MUTATE="gateway/core.py"
        # the Rig tests that reach the network, names, talkers and journal parts of core.py, the learner's tests
        # (the core's _adapt and _apply_learned) and the learned check's (_check_learned); not test_properties.py
        # (each run would take minutes) nor the real-time test_gateway_harness.py
        TESTS="tests/test_core_behaviour.py tests/test_gateway_inputs.py tests/test_gateway_faults.py
tests/test_controlled_stop.py tests/test_network.py tests/test_input_names.py tests/test_gateway_talkers.py
tests/test_joystick_interop.py tests/test_state_log.py tests/test_adaptation.py tests/test_learned_check.py" ;;
esac
WORK="${MUTATION_DIR:-/tmp/lp19-mutation-$TARGET}"
PY="${PYTHON:-$REPO/.venv/bin/python}"
MUTMUT="$(dirname "$PY")/mutmut"
rm -rf "$WORK"
mkdir -p "$WORK/tests"
cp -r "$REPO/gateway" "$REPO/dbc" "$REPO/sim" "$REPO/verification" "$WORK/"
cp "$REPO/tests/conftest.py" "$REPO/tests/gateway_helpers.py" "$WORK/tests/"
set -f                                          # the globs in MUTATE are mutmut's, not the shell's
SELECTION=""
for t in $TESTS; do                             # a behaviour file not written yet is left out
    if [ -f "$REPO/${t%%::*}" ]; then cp "$REPO/${t%%::*}" "$WORK/tests/"; SELECTION="$SELECTION $t"; fi
done
mkdir -p "$WORK/docs" && cp "$REPO/docs/faults.md" "$WORK/docs/"   # test_fault_doc_is_up_to_date reads it
find "$WORK" -name __pycache__ -prune -exec rm -rf {} +
cat > "$WORK/pyproject.toml" <<'EOF'
[tool.pytest.ini_options]
testpaths = ["tests"]
EOF
{
    echo "[mutmut]"
    echo "source_paths = gateway/"
    echo "only_mutate ="
    for m in $MUTATE; do echo "    $m"; done
    echo "also_copy ="
    echo "    dbc/"
    echo "    docs/"
    echo "    sim/"
    echo "    verification/"
    echo "pytest_add_cli_args = -p no:cacheprovider -q"
    echo "pytest_add_cli_args_test_selection ="
    for t in $SELECTION; do echo "    $t"; done
} > "$WORK/setup.cfg"
cd "$WORK"
if [ -n "${MUTATION_SEED:-}" ]; then
    # mutmut 3.10 keeps a verdict while its function's source hash is unchanged and re-runs only mutants without one;
    # the seeded mutant file is dated 1970, older than the copied source, so mutmut regenerates the mutants and
    # merges the verdicts by that hash
    set -f
    "$PY" - "$WORK" $MUTATE -- $MUTATION_SEED <<'PYEOF'
import json, os, shutil, sys
work, rest = sys.argv[1], sys.argv[2:]
split = rest.index("--")
modules, seeds = rest[:split], rest[split + 1:]
for module in modules:
    merged = None
    for seed in seeds:
        meta = os.path.join(seed, "mutants", module + ".meta")
        if not os.path.exists(meta):
            continue
        data = json.load(open(meta))
        if merged is None:
            merged, source = data, seed
        elif data["hash_by_function_name"] == merged["hash_by_function_name"]:
            merged["exit_code_by_key"].update({k: v for k, v in data["exit_code_by_key"].items() if v is not None})
        else:
            print(f"not seeded from {seed}: {module} there is another version than in {source}")
    if merged is None:
        continue
    kept = {k: (v if v == 1 else None) for k, v in merged["exit_code_by_key"].items()}
    merged["exit_code_by_key"] = kept
    out = os.path.join(work, "mutants", module)
    os.makedirs(os.path.dirname(out), exist_ok=True)
    shutil.copy2(os.path.join(source, "mutants", module), out)
    json.dump(merged, open(out + ".meta", "w"))
    os.utime(out, (0, 0))
    print(f"seeded {module}: {sum(v == 1 for v in kept.values())} killed verdicts from {' '.join(seeds)}")
PYEOF
    set +f
fi
export LP19_HYPOTHESIS_SCALE="${MUTATION_SCALE:-1}"
start=$(date +%s)
echo "target $TARGET: mutating $MUTATE; tests:$SELECTION"
set +f
nice -n 15 "$MUTMUT" run --max-children "${MUTATION_CHILDREN:-2}" "$@" || true
end=$(date +%s)
echo "mutmut run took $((end - start)) s"
"$MUTMUT" results --all true > "$WORK/results.txt" 2>&1 || "$MUTMUT" results > "$WORK/results.txt" 2>&1 || true
grep -c ": killed" "$WORK/results.txt" || true
grep -E ": (survived|no tests|timeout|suspicious)" "$WORK/results.txt" || true
echo "results: $WORK/results.txt; show a mutant with: (cd $WORK && $MUTMUT show NAME)"
