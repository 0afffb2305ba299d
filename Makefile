# lcbench: the user's menu. `make help` lists the targets.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
PY := $(BIN)/python
# Exact versions and hashes of everything setup installs (make lock); torch's CPU build first
LOCK := requirements.lock
TORCH := torch==2.13.0
export SDL_VIDEODRIVER := dummy
export MPLBACKEND := Agg

.PHONY: help setup test test-fast lint format bench smoke reproduce ablation report anatomy results ui server clean mutate
SMOKE := outputs/smoke
# the smoke sweeps' claims, one-at-a-time, calibration and transfer sections (their worlds, at
# toy scale; the default world's runs are the smoke experiment's, found again by smoke_claims and
# smoke_transfer)
SMOKE_REPORT := "claims_experiments=[smoke,smoke_claims]","claims_worlds=[default,no_yield,struck_stay,original_code,sumo]","one_at_a_time_worlds=[default,no_yield,struck_stay]","calibration_experiment=smoke_calibration","transfer_experiments=[smoke_transfer]"
PORT ?= 5000
MODEL ?= models:/lcbench-rule-dqn/latest
MUTATE_JOBS ?= 2
MUTANTS ?=

help:  ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-10s %s\n", $$1, $$2}'

$(BIN)/lcbench-train: pyproject.toml $(LOCK)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet "$(TORCH)"
	$(PY) -m pip install --quiet --require-hashes -r $(LOCK)
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e . --config-settings editable_mode=compat
	@touch $@

setup: $(BIN)/lcbench-train  ## create .venv from nothing (torch CPU first, then requirements.lock, then lcbench)

# Where pip finds torch's CPU build (here: pip's find-links); elsewhere a page of wheel links, e.g.
# make lock TORCH_CPU=https://download.pytorch.org/whl/torch/
TORCH_CPU ?= $(shell $(PY) -m pip config get global.find-links 2>/dev/null)
UPGRADE ?=

.PHONY: lock
lock: setup  ## rewrite requirements.lock from pyproject.toml's ranges, then setup (UPGRADE=1: newest)
	echo "$(TORCH)" | $(BIN)/uv pip compile pyproject.toml - --all-extras --generate-hashes \
	  --python $(PY) $(foreach links,$(TORCH_CPU),--find-links $(links)) $(if $(UPGRADE),--upgrade) \
	  --custom-compile-command "make lock" --quiet --output-file $(LOCK)
	$(MAKE) setup

test: setup  ## run every test, the slow end-to-end smoke included
	$(PY) -m pytest -q

test-fast: setup  ## unit tests only
	$(PY) -m pytest -q -m "not slow"

mutate: setup  ## mutation testing of the rule modules, then the survivors (hours; docs/testing.md)
	set -f; $(BIN)/mutmut run --max-children $(MUTATE_JOBS) $(MUTANTS)
	@echo "=== mutants not killed (mutmut show <name> for the diff):"
	@$(BIN)/mutmut results | { grep -v ': not checked$$' || echo "    none"; }

lint: setup  ## ruff lint and format check
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: setup  ## apply ruff's fixes and formatting
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

bench: setup  ## environment (and training) throughput on this machine
	$(PY) -m pipelines.bench

reproduce: setup  ## import results/runs, every experiment (paper table, calibration, claims, ...), then the report (reports/)
	$(PY) -m pipelines.reproduce

ablation: setup  ## only the reward-function ablation sweep, then the report
	$(PY) -m pipelines.reproduce experiments=[reward_ablation]

.PHONY: precision
precision: setup  ## only the bfloat16-against-float32 sweep (experiment precision), then the report
	$(PY) -m pipelines.reproduce experiments=[precision]

.PHONY: hpo
hpo: setup  ## Optuna search of DQN's and rule-based DQN's lr, gamma, target copy, batch (resumes)
	$(PY) -m pipelines.train --multirun experiment=hpo_dqn

smoke: setup  ## the same pipeline at toy scale into a fresh store under outputs/smoke (a few minutes)
	rm -rf $(SMOKE)
	MLFLOW_TRACKING_URI=sqlite:///$(CURDIR)/$(SMOKE)/mlflow.db $(PY) -m pipelines.reproduce \
	  experiments=[smoke,smoke_calibration,smoke_claims,smoke_transfer] import_archive=false \
	  'report_overrides=["experiment_name=smoke","out_dir=$(SMOKE)/report",$(SMOKE_REPORT)]'

results: setup  ## export the store's finished runs to results/runs (commit them: make reproduce imports them)
	$(PY) -m pipelines.archive action=export

report: setup  ## regenerate reports/ from what MLflow holds
	$(PY) -m pipelines.report

anatomy: setup  ## what the test collisions were: colliding test laps replayed and classified (reports/collisions.md)
	$(PY) -m pipelines.anatomy $(if $(wildcard reports/collisions.csv),earlier=reports/collisions.csv)

ui: setup  ## MLflow dashboard for the project's store on http://127.0.0.1:$(PORT)
	$(BIN)/mlflow ui --backend-store-uri sqlite:///$(CURDIR)/mlflow.db --host 127.0.0.1 --port $(PORT)

server: setup  ## a tracking server (SQLite + local artifacts) on 127.0.0.1:$(PORT) for MLFLOW_TRACKING_URI
	$(BIN)/mlflow server --backend-store-uri sqlite:///$(CURDIR)/mlflow-server.db \
	  --artifacts-destination $(CURDIR)/mlartifacts --host 127.0.0.1 --port $(PORT)

.PHONY: register serve-policy
register: setup  ## register train run RUN's policy in the model registry (NAME=lcbench-rule-dqn)
	$(PY) -m pipelines.register run_id=$(RUN) $(if $(NAME),model_name=$(NAME))

serve-policy: setup  ## serve a policy (MODEL=runs:/<id>/policy, default the newest registered) on 127.0.0.1:$(PORT)
	PATH="$(CURDIR)/$(BIN):$$PATH" MLFLOW_TRACKING_URI="$${MLFLOW_TRACKING_URI:-sqlite:///$(CURDIR)/mlflow.db}" \
	  $(BIN)/mlflow models serve -m "$(MODEL)" --env-manager local --host 127.0.0.1 --port $(PORT)

clean:  ## remove caches (keeps .venv and mlflow.db)
	rm -rf .pytest_cache .ruff_cache outputs multirun
