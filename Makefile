# Two commands on a fresh clone (README, Quickstart):
#   make run    set up .venv and run the default experiment
#   make test   set up .venv and run the test suite
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test e2e bench install clean

$(STAMP): pyproject.toml constraints.txt plugins/rl-lab-sarsa/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade "pip>=24"
	$(BIN)/python -m pip install --quiet -c constraints.txt -e ".[test]"
	$(BIN)/python -m pip install --quiet -c constraints.txt -e plugins/rl-lab-sarsa
	touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(BIN)/rl-lab $(ARGS)

# -n auto: one pytest worker per core (pytest-xdist); the tests share no state but their tmp dirs
test: $(STAMP)
	$(BIN)/python -m pytest -n auto -m "not e2e" $(ARGS)

# the slow end-to-end tests against real services (needs Debian's postgresql and chromium; .ci/run installs them)
e2e: $(STAMP)
	$(BIN)/python -m pytest -n auto -m e2e $(ARGS)

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_foundation.py
	$(BIN)/python benchmarks/bench_dpoac.py

clean:
	rm -rf $(VENV)
