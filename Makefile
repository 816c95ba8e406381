# Quick start:  `make demo` runs the live pipeline on simulated hardware; `make test` runs the tests.
# Both create the virtual environment .venv and install cofuse into it first.

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test bench clean

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.version_info >= (3, 11) or sys.exit("cofuse needs Python >= 3.11; this is " + sys.version.split()[0] + " (set PYTHON=...)")'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/cofuse up --scenario paper-2d --formations 2 --duration 30 --rerun-save out/demo.rrd

# Two workers, each taking the next test when it is free: most of the suite's time is live runs
# waiting on the wall clock (a 30 s pipeline run uses a fraction of a core), which then overlap.
test: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist worksteal

bench: $(STAMP)
	$(BIN)/cofuse bench engine

clean:
	rm -rf $(VENV) out
