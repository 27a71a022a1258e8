# GeoCond-ROS: the two commands are `make demo` and `make test`; each sets up what it needs.
SHELL := /bin/bash
.SHELLFLAGS := -eo pipefail -c
ENV := . scripts/env.sh
PYTEST_ARGS ?=
# pytest-xdist workers (0: one process); a test file stays on one worker (its module fixtures run once)
TEST_WORKERS ?= 2
XDIST = -n $(TEST_WORKERS) --dist loadfile

.PHONY: setup test test-core demo bench model control real lock clean help

help:  ## list the targets
	@grep -E '^[a-z]+:.*##' $(MAKEFILE_LIST) | sed 's/:.*## /\t/'

setup:  ## create/refresh .venv, install pins, build msg_defs (idempotent)
	@bash scripts/setup.sh

test: setup  ## run the whole test suite
	@$(ENV) && python -m pytest tests $(XDIST) $(PYTEST_ARGS)

test-core: setup  ## the core tests only (tests/core and the architecture check; no ROS process, no DDS)
	@$(ENV) && python -m pytest tests/core tests/test_architecture.py $(XDIST) $(PYTEST_ARGS)

demo: setup  ## run the main job on the bundled bag
	@$(ENV) && bash scripts/demo.sh

bench: setup  ## run every benchmark (each prints one JSON object)
	@$(ENV) && for b in benchmarks/bench_*.py; do echo "== $$b"; python "$$b"; done

model: setup  ## rebuild the training table and the shipped checkpoints + reports
	@$(ENV) && bash scripts/make_model.sh

control: setup  ## the control-signal experiments (pose-graph fusion, calibration, curation, capture, streaming)
	@$(ENV) && bash scripts/control.sh

real: setup  ## the real-photo set and its reports: make real REAL=/path/to/strecha (see scripts/make_real.sh)
	@$(ENV) && REAL="$(REAL)" bash scripts/make_real.sh

lock:  ## re-resolve requirements.in into requirements.lock (needs the package registry)
	@bash scripts/lock.sh

clean:  ## remove the venv and build outputs
	rm -rf .venv build *.egg-info
