# The two commands a new user needs: `make demo` and `make test`.
# Both create (or reuse) .venv and install evtele into it: `make demo` with the
# runtime dependencies only, `make test` adds the test extras.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test
MUTATION_STAMP := $(VENV)/.installed-mutation
# workers for `make mutation`: four per core, because the CAN-bus tests that judge the
# transport's mutants mostly wait on threads and timers (docs/MUTATION.md)
MUTATION_JOBS ?= $(shell echo $$((4 * $$(nproc))))

.PHONY: demo test venv bench mutation clean

$(PY):
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found; install Python 3.11 or run 'make PYTHON=/path/to/python3.11'"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml setup.py constraints.txt | $(PY)
	$(PY) -m pip install --quiet -c constraints.txt -e .
	touch $(STAMP)

$(TEST_STAMP): pyproject.toml setup.py constraints.txt | $(PY)
	$(PY) -m pip install --quiet -c constraints.txt -e ".[test]"
	touch $(STAMP) $(TEST_STAMP)

$(MUTATION_STAMP): pyproject.toml setup.py constraints.txt | $(PY)
	$(PY) -m pip install --quiet -c constraints.txt -e ".[test,mutation]"
	touch $(STAMP) $(TEST_STAMP) $(MUTATION_STAMP)

venv: $(TEST_STAMP)

demo: $(STAMP)
	$(VENV)/bin/evtele demo --out out/demo

test: $(TEST_STAMP)
	$(PY) -m pytest -q

# Mutation testing of the nodes, triggers, divergences, wire and transports (mutmut,
# configured in pyproject.toml [tool.mutmut]); not part of `make test` nor CI.
# A fresh run each time (mutants/ is rebuilt); the report lists every survivor.
mutation: $(MUTATION_STAMP)
	rm -rf mutants
	OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 $(PY) tools/mutation_report.py --run --jobs $(MUTATION_JOBS)

bench: $(TEST_STAMP)
	$(PY) tools/bench_control.py
	$(PY) tools/bench_episode.py

clean:
	rm -rf $(VENV) out mutants .pytest_cache .mypy_cache
