# lcbench: the user's menu. `make help` lists the targets.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
PY := $(BIN)/python
export SDL_VIDEODRIVER := dummy
export MPLBACKEND := Agg

.PHONY: help setup test test-fast lint format bench smoke reproduce ablation report ui server clean

help:  ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-10s %s\n", $$1, $$2}'

$(BIN)/lcbench-train: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet "torch==2.13.0"
	$(PY) -m pip install --quiet -e ".[dev]"
	@touch $@

setup: $(BIN)/lcbench-train  ## create .venv from nothing (torch CPU first, then lcbench)

test: setup  ## run every test, the slow end-to-end smoke included
	$(PY) -m pytest -q

test-fast: setup  ## unit tests only
	$(PY) -m pytest -q -m "not slow"

lint: setup  ## ruff lint and format check
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: setup  ## apply ruff's fixes and formatting
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

bench: setup  ## environment (and training) throughput on this machine
	$(PY) -m pipelines.bench

clean:  ## remove caches (keeps .venv and mlflow.db)
	rm -rf .pytest_cache .ruff_cache outputs multirun
