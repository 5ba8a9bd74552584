# Quick start: `make demo` and `make test`. Both install everything into .venv first (idempotent).
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PYTEST_ARGS ?=

.PHONY: install demo lint test test-fast bench clean

install: $(STAMP)

$(STAMP): requirements.lock setup.py
	@# open3d's CPU wheel links libusb; install the Debian library when it is missing
	@ldconfig -p | grep -q libusb-1.0.so.0 || { apt-get update -qq && apt-get install -y -qq libusb-1.0-0; }
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -r requirements.lock
	$(PY) -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e .
	@touch $@

demo: $(STAMP)
	$(PY) -m spore_ros.tools.cli demo

lint: $(STAMP)
	$(VENV)/bin/lint-imports --no-cache --no-logo .importlinter
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

test: lint
	$(PY) -m pytest -q --durations=20 $(PYTEST_ARGS) tests

test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow and not ros" $(PYTEST_ARGS) tests

bench: $(STAMP)
	$(PY) bench/refine.py

clean:
	rm -rf $(VENV) build install log *.egg-info
