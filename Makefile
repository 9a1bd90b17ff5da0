# Two commands do all set-up on a fresh machine with Python >= 3.10:
#   make run    create .venv, install marl_drive, drive the built-in default (loop, 4 egos)
#   make test   create .venv, install marl_drive with test extras, run the test suite
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: setup run test bench

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# the CPU build of torch; an open range would pull a multi-GB CUDA build
	$(PY) -m pip install --quiet "torch==2.13.0"
	$(PY) -m pip install --quiet -e ".[test]"
	touch $@

setup: $(VENV)/.installed

run: setup
	$(VENV)/bin/marl-drive run loop --agents 4 --episodes 1

test: setup
	$(PY) -m pytest -q

bench: setup
	$(PY) benchmarks/env_throughput.py
