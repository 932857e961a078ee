#!/usr/bin/env bash
# Mutation testing of gateway/safety.py with mutmut 3 (issue 5), without touching the repo's config files.
#
#   bash benchmarks/mutation.sh            # full run, results in $MUTATION_DIR (default /tmp/lp19-mutation)
#   MUTATION_SCALE=0.25 bash benchmarks/mutation.sh   # fewer hypothesis examples per test run (faster)
#
# mutmut 3 takes its settings only from [tool.mutmut] in pyproject.toml or [mutmut] in setup.cfg, never from
# the command line. So this script copies what the tests need (gateway/, dbc/, the relevant tests) into a
# scratch directory, writes a setup.cfg with the [mutmut] section there, and runs mutmut in that copy. The
# repository itself is only read. Tests run against the mutants: tests/test_safety.py,
# tests/test_safety_coverage.py and the supervisor properties of tests/test_properties.py (the cycle
# properties go through the whole core and would make one test run take a minute).
#
# Needs: pip install mutmut (3.x) into .venv.
set -euo pipefail
REPO="$(cd "$(dirname "$0")/.." && pwd)"
WORK="${MUTATION_DIR:-/tmp/lp19-mutation}"
PY="${PYTHON:-$REPO/.venv/bin/python}"
MUTMUT="$(dirname "$PY")/mutmut"
rm -rf "$WORK"
mkdir -p "$WORK/tests"
cp -r "$REPO/gateway" "$REPO/dbc" "$WORK/"
cp "$REPO/tests/conftest.py" "$REPO/tests/test_safety.py" "$REPO/tests/test_safety_coverage.py" \
   "$REPO/tests/test_properties.py" "$WORK/tests/"
mkdir -p "$WORK/docs" && cp "$REPO/docs/faults.md" "$WORK/docs/"   # test_fault_doc_is_up_to_date reads it
find "$WORK" -name __pycache__ -prune -exec rm -rf {} +
cat > "$WORK/pyproject.toml" <<'EOF'
[tool.pytest.ini_options]
testpaths = ["tests"]
EOF
cat > "$WORK/setup.cfg" <<'EOF'
[mutmut]
source_paths = gateway/
only_mutate = gateway/safety.py
also_copy =
    dbc/
    docs/
pytest_add_cli_args = -p no:cacheprovider -q
pytest_add_cli_args_test_selection =
    tests/test_safety.py
    tests/test_safety_coverage.py
    tests/test_properties.py::test_supervisor_invariants_hold_for_any_inputs_and_limits
    tests/test_properties.py::test_integrity_counter_matches_a_reference_model
    tests/test_properties.py::test_timeouts_trip_exactly_above_their_limit
EOF
cd "$WORK"
export LP19_HYPOTHESIS_SCALE="${MUTATION_SCALE:-1}"
start=$(date +%s)
"$MUTMUT" run "$@" || true
end=$(date +%s)
echo "mutmut run took $((end - start)) s"
"$MUTMUT" results --all true > "$WORK/results.txt" 2>&1 || "$MUTMUT" results > "$WORK/results.txt" 2>&1 || true
grep -c ": killed" "$WORK/results.txt" || true
grep -E ": (survived|no tests|timeout|suspicious)" "$WORK/results.txt" || true
echo "results: $WORK/results.txt; show a mutant with: (cd $WORK && $MUTMUT show NAME)"
