# make demo | make test | make lint | make bench: each sets up .venv (with the project and its extras) first.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: setup demo test test-slow lint bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	$(BIN)/rerun analytics disable >/dev/null 2>&1 || true  # before the rerun CLI ever runs
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/pieso-hil run configs/pme1r_demo.yaml --duration 60

# The browser test renders the Rerun web viewer in Debian's chromium: installed here, outside the
# loopback-only namespace, where the machine allows it (the test skips with the reason elsewhere,
# and fails under CI).
CHROMIUM_SETUP = command -v chromium >/dev/null 2>&1 || { if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null || echo "make test: chromium could not be installed; the browser test skips (and fails under CI)"; else echo "make test: chromium missing and apt-get not usable here; the browser test skips (and fails under CI)"; fi; }

# `make test`: the suite but its long scenarios (under 10 minutes on 2 cores); `make test-slow`:
# those (the paper's tables, the bench, the seed sweeps, the browser); CI runs both.
# make test's tests on one pytest-xdist worker per core, at most two (CI's machine has two; much
# of a test is waiting on real-time runs); the slow lane's one at a time (the browser test
# measures a viewer's lag and wants the machine).
TEST_WORKERS ?= -n auto --maxprocesses=2
test: $(STAMP)
	# inside a network namespace with only loopback up (tools/isolated)
	tools/isolated $(BIN)/python -m pytest -m "not slow" $(TEST_WORKERS) $(PYTEST_ARGS)

test-slow: $(STAMP)
	@$(CHROMIUM_SETUP)
	tools/isolated $(BIN)/python -m pytest -m slow $(PYTEST_ARGS)

# ruff (lint and format check, 100 columns) and mypy, as configured in pyproject.toml
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

bench: $(STAMP)
	tools/isolated $(BIN)/python -m bench

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .hypothesis
