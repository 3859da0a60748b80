# Two commands on a fresh clone (README, Quickstart):
#   make run    set up .venv and run the default experiment
#   make test   set up .venv and run the test suite
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test

.PHONY: run test e2e bench install install-test clean

# what running needs: rl-lab and its dependencies, pinned by constraints.txt
$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade "pip>=24"
	$(BIN)/python -m pip install --quiet -c constraints.txt -e .
	touch $(STAMP)

# the test stack on top (pytest, the launchers, PostgreSQL's driver, Playwright, Optuna) and the example plugin
$(TEST_STAMP): $(STAMP) plugins/rl-lab-sarsa/pyproject.toml
	$(BIN)/python -m pip install --quiet -c constraints.txt -e ".[test]" -e plugins/rl-lab-sarsa
	touch $(TEST_STAMP)

install: $(STAMP)

install-test: $(TEST_STAMP)

run: $(STAMP)
	$(BIN)/rl-lab $(ARGS)

# -n auto: one pytest worker per core (pytest-xdist); the tests share no state but their tmp dirs
test: $(TEST_STAMP)
	$(BIN)/python -m pytest -n auto -m "not e2e and not slow" $(ARGS)

# the end-to-end tests against real services (needs Debian's postgresql, chromium, slurm-wlm and munge; .ci/run
# installs them) and the long multi-process runs (marked slow)
e2e: $(TEST_STAMP)
	$(BIN)/python -m pytest -n auto -m "e2e or slow" $(ARGS)

bench: $(TEST_STAMP)
	$(BIN)/python benchmarks/bench_foundation.py
	$(BIN)/python benchmarks/bench_dpoac.py

clean:
	rm -rf $(VENV)
