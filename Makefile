# Two commands do all set-up on a fresh machine with Python >= 3.11:
#   make run    create .venv, install marl_drive, train PPO on the built-in default (merge, 4
#               egos, 8 scenes, 200k frames, a few minutes on 2 cores), then evaluate the
#               checkpoint beside the random, keep_lane and sumo baselines on the same episodes
#   make test   create .venv, install marl_drive with test extras, run the test suite (in
#               TEST_WORKERS=2 processes, a test file per process at a time, 0 for one process;
#               the 25 slowest shown), then the tests that start Ray (marker `ray`) alone: Ray's
#               own processes slow down several-fold beside another test process on 2 cores
#   make lint   the checks CI runs before the tests: ruff lint, ruff format check, mypy
#   make min-versions  the fast suite in a fresh venv with every requirement at its lower bound
#   make docs   build the documentation site into site/ (warnings are errors); docs-serve: preview it
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
TEST_WORKERS ?= 2

.PHONY: setup run test lint bench docs docs-serve min-versions

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# the CPU build of torch; an open range would pull a multi-GB CUDA build
	$(PY) -m pip install --quiet "torch==2.13.0"
	$(PY) -m pip install --quiet -e ".[test]"
	touch $@

setup: $(VENV)/.installed

run: setup
	$(VENV)/bin/marl-drive train algo=ppo scenario=merge env.n_agents=4 env.num_envs=8 \
		collector.total_frames=200000 run_dir=runs/default
	$(VENV)/bin/marl-drive eval checkpoint=runs/default episodes=15 'baselines=[random,keep_lane,sumo]'

test: setup
	status=0; \
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile --durations=25 -m "not ray" || status=$$?; \
	$(PY) -m pytest -q --durations=10 -m ray || { s=$$?; [ $$s -eq 5 ] || status=$$s; }; \
	exit $$status

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

bench: setup
	$(PY) benchmarks/env_throughput.py

docs: setup
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict

docs-serve: setup
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs serve

min-versions:
	bash .ci/min_versions.sh
