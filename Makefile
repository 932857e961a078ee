# Two commands do all the set-up on a fresh machine:
#   make bench   - gateway + simulated machine + scripted operator on the in-process virtual bus
#   make test    - the HIL tests on vcan0 (deploy/hil/test-hil; LP19_HIL_STRICT=0 makes them advisory), then the test
#                  suite, which runs whatever the HIL stage said; either failing fails make test (what .ci/run calls)
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
STAMP   = $(VENV)/.installed

.PHONY: bench test analyze benchmark clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q -e '.[test,plots]'
	touch $(STAMP)

bench: $(STAMP)
	$(BIN)/gateway bench

test: $(STAMP)
	@rc=0; deploy/hil/test-hil $(BIN)/python || rc=$$?; \
	$(BIN)/python -m pytest -q || rc=$$?; \
	[ $$rc -eq 0 ] || echo "make test: FAILED (exit $$rc; the HIL stage's verdict is above the unit tests')" >&2; \
	exit $$rc

analyze: $(STAMP)
	$(BIN)/gateway analyze --speed 0.39

benchmark: $(STAMP)
	$(BIN)/python benchmarks/bench_kinematics.py

clean:
	rm -rf $(VENV) build *.egg-info
