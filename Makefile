# Quick start: `make demo` and `make test`. Both install everything into .venv first (idempotent).
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# vision_msgs / tf2_msgs built into the venv (nothing built where a ROS install provides them)
MSGS_STAMP := $(VENV)/.interfaces
MSGS_SOURCES := $(wildcard msg_bridge/interfaces/*.py msg_bridge/interfaces/*/msg/*.msg)
PYTEST_ARGS ?=
# test processes: each takes whole test modules (their fixtures built once); 0 = the suite in this process
TEST_WORKERS ?= 2

.PHONY: install demo lint test test-fast bench clean

install: $(STAMP) $(MSGS_STAMP)

$(STAMP): requirements.lock setup.py
	@# open3d's CPU wheel links libusb; install the Debian library when it is missing
	@ldconfig -p | grep -q libusb-1.0.so.0 || { apt-get update -qq && apt-get install -y -qq libusb-1.0-0; }
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -r requirements.lock
	$(PY) -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e .
	@touch $@

$(MSGS_STAMP): $(STAMP) $(MSGS_SOURCES)
	@# rosidl_generate_interfaces compiles C / C++: CMake and g++ from Debian when missing
	@command -v cmake >/dev/null && command -v g++ >/dev/null || { apt-get update -qq && apt-get install -y -qq cmake g++; }
	$(PY) -m msg_bridge.interfaces.build
	@touch $@

demo: install
	$(PY) -m spore_ros.tools.cli demo

lint: install
	$(VENV)/bin/lint-imports --no-cache --no-logo .importlinter
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

test: lint
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile --durations=20 $(PYTEST_ARGS) tests

test-fast: install
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile -m "not slow and not ros" $(PYTEST_ARGS) tests

bench: install
	$(PY) bench/refine.py

clean:
	rm -rf $(VENV) build install log *.egg-info
