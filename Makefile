# The two commands a new user needs: `make demo` and `make test`.
# Both create (or reuse) .venv and install evtele into it: `make demo` with the
# runtime dependencies only, `make test` adds the test extras.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test

.PHONY: demo test venv bench clean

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

venv: $(TEST_STAMP)

demo: $(STAMP)
	$(VENV)/bin/evtele demo --out out/demo

test: $(TEST_STAMP)
	$(PY) -m pytest -q

bench: $(TEST_STAMP)
	$(PY) tools/bench_control.py
	$(PY) tools/bench_episode.py

clean:
	rm -rf $(VENV) out .pytest_cache .mypy_cache
