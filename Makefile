# Two commands do everything from a fresh clone:
#   make run    set up .venv, install the pinned dependencies, run the main job
#   make test   same set-up, run the test suite (make test-fast: the unit lane alone)
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed

.PHONY: run test test-fast setup clean bench weights

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# torch first and pinned: pip takes the CPU build that lies on this disk
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/python -m experiments.main

# Two workers, one test file each at a time (a file's module fixtures stay in one worker): the live tests
# wait on lock-step stacks much of the time, so two files share the two cores well. Files are handed out in
# collection order, which tests/conftest.py makes the slowest lane first (xdist's own reorder, files with the
# most tests first, left the long live files for the end). XDIST= runs serially.
XDIST ?= -n 2 --dist loadfile --no-loadscope-reorder

# --durations: the slowest tests in the log, to keep the suite inside its budget (about 20 min on two cores).
test: $(STAMP)
	$(BIN)/python -m pytest $(XDIST) --durations=15 tests

# The unit lane only (pure cores, in-process shells; no router, no processes).
test-fast: $(STAMP)
	$(BIN)/python -m pytest $(XDIST) tests/unit -m unit

# The experts from nothing (datasets, training, mining, calibration, export, evaluation, model card);
# steps already up to date are skipped, a killed run continues: python -m experiments.pipeline --help.
# WEIGHTS_PARALLEL: cores to fill with independent steps (the far and near chains, the datasets) side by side.
WEIGHTS_PARALLEL ?= 2
weights: $(STAMP)
	$(BIN)/python -m experiments.pipeline --parallel $(WEIGHTS_PARALLEL)

bench: $(STAMP)
	$(BIN)/python -m bench.sim
	$(BIN)/python -m bench.detector

clean:
	rm -rf $(VENV) runs
