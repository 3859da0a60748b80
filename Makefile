# Two commands on a fresh clone (README, Quickstart):
#   make run    set up .venv and run the default experiment
#   make test   set up .venv and run the test suite
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test
DOCS_STAMP := $(VENV)/.installed-docs

.PHONY: run test e2e bench docs install install-test clean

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

# the documentation site's builder (mkdocs, mkdocs-material)
$(DOCS_STAMP): $(STAMP)
	$(BIN)/python -m pip install --quiet -c constraints.txt -e ".[docs]"
	touch $(DOCS_STAMP)

install: $(STAMP)

install-test: $(TEST_STAMP)

run: $(STAMP)
	$(BIN)/rl-lab $(ARGS)

# -n auto: one pytest worker per core (pytest-xdist); the tests share no state but their tmp dirs;
# --dist worksteal: a worker that runs out of tests takes the other's, so no core idles at the end
test: $(TEST_STAMP)
	$(BIN)/python -m pytest -n auto --dist worksteal -m "not e2e and not slow" $(ARGS)

# the end-to-end tests against real services (needs Debian's postgresql, chromium, slurm-wlm and munge; .ci/run
# installs them) and the long multi-process runs (marked slow)
e2e: $(TEST_STAMP)
	$(BIN)/python -m pytest -n auto --dist worksteal -m "e2e or slow" $(ARGS)

bench: $(TEST_STAMP)
	$(BIN)/python benchmarks/bench_foundation.py
	$(BIN)/python benchmarks/bench_dpoac.py

# the site in site/, strict: a warning (a broken link or anchor, a page missing from the nav) fails;
# the reference pages are generated from the code during the build (tools/reference.py, a mkdocs hook);
# NO_MKDOCS_2_WARNING: mkdocs-material prints its end-of-life notice (May 2027) on every build otherwise
docs: $(DOCS_STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --site-dir site

clean:
	rm -rf $(VENV)
