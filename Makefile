# Quick start: `make demo` runs the platoon, `make test` passes the tests.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
STAMP_TEST := $(VENV)/.installed-test

.PHONY: demo test test-fast test-faults test-fuzz lint bench paper paper-sweep clean

$(PY):
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install --quiet -e .
	touch $@

$(STAMP_TEST): pyproject.toml | $(PY)
	$(PY) -m pip install --quiet -e '.[test]'
	touch $@ $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/platoon run

# Two workers (pytest-xdist), the machine's two cores: most tests wait on processes they start.
# Tests marked xdist_group share one worker (--dist loadgroup): their module's fixture is made once.
test: $(STAMP_TEST)
	$(PY) -m pytest -q -n 2 --dist loadgroup

# The tests that start no process and brute-force no solver: under a minute.
test-fast: $(STAMP_TEST)
	$(PY) -m pytest -q -m "not slow"

# The whole fault matrix: every node kind x way to fail x on_failure x clock, one real run each
# (make test runs three cells drawn from a seed).
test-faults: $(STAMP_TEST)
	PLATOON_FAULT_MATRIX=all $(PY) -m pytest -q tests/runtime/test_fault_matrix.py

# 500 configs drawn one step off the shipped ones (tests/runtime/test_fuzz.py; make test draws 30).
test-fuzz: $(STAMP_TEST)
	PLATOON_FUZZ=500 $(PY) -m pytest -q -s tests/runtime/test_fuzz.py

lint: $(STAMP_TEST)
	$(VENV)/bin/ruff check platoon agents tests examples
	$(VENV)/bin/ruff format --check platoon agents tests examples
	$(VENV)/bin/mypy platoon agents
	$(VENV)/bin/lint-imports

# Solver benchmark (enumeration against CPLEX); the runtime against the in-process loop (--quick:
# K = 1, 10, 20); then whole platoons of 1, 5, 10, 20 followers, lockstep and realtime.
bench: $(STAMP_TEST)
	$(VENV)/bin/platoon bench
	$(VENV)/bin/platoon bench-platoon --quick --json recordings/bench/quick.json
	$(VENV)/bin/platoon bench-platoon --json recordings/bench/platoon.json

# The paper's three simulated settings: run, record, report (reports/<fig>/).
paper: $(STAMP)
	for fig in fig6_7 fig8_9 fig10_11; do \
		$(VENV)/bin/platoon run configs/paper_$$fig.toml --record recordings/paper_$$fig.mcap --overwrite && \
		$(VENV)/bin/platoon report recordings/paper_$$fig.mcap --out reports/$$fig || exit 1; \
	done

paper-sweep: $(STAMP)
	$(VENV)/bin/platoon sweep configs/sweeps/paper_claims.toml --out reports/paper_sweep --jobs 2
	$(VENV)/bin/python -m platoon.studies.claims reports/paper_sweep/results.csv

clean:
	rm -rf $(VENV) build *.egg-info
