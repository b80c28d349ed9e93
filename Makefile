# The README's two commands call `make demo` and `make test`; both set everything up first.
SHELL := /bin/bash
VENV := .venv
BIN := $(VENV)/bin
ARTIFACTS ?= ./artifacts
PORT ?= 4200
POOL ?= local

.PHONY: setup demo test test-all bench serve pool deploy worker trigger clean

setup:
	@bash scripts/setup.sh

## The main job on the built-in synthetic dataset (demo profile).
demo: setup
	$(BIN)/nvsgrasp run --dataset synthetic --profile demo --artifacts $(ARTIFACTS)

## The default test suite (what CI runs).
test: setup
	$(BIN)/python -m pytest -q

bench: setup
	@for b in bench/bench_*.py; do echo "== $$b"; $(BIN)/python -m bench.$$(basename $$b .py) || exit 1; done

## The laptop path with a Prefect server and a process worker (see README).
serve: setup
	PREFECT_SERVER_ANALYTICS_ENABLED=false PREFECT_UI_API_URL=http://127.0.0.1:$(PORT)/api $(BIN)/prefect server start --host 127.0.0.1 --port $(PORT)

pool: setup
	PREFECT_API_URL=http://127.0.0.1:$(PORT)/api $(BIN)/prefect work-pool create $(POOL) --type process --overwrite

deploy: setup
	PROJECT_ROOT=$(CURDIR) PREFECT_API_URL=http://127.0.0.1:$(PORT)/api $(BIN)/prefect deploy --prefect-file deployment.yaml --all

worker: setup
	PREFECT_API_URL=http://127.0.0.1:$(PORT)/api $(BIN)/prefect worker start --pool $(POOL)

trigger: setup
	PREFECT_API_URL=http://127.0.0.1:$(PORT)/api $(BIN)/prefect deployment run 'nvs-grasp/local' --watch

clean:
	rm -rf $(ARTIFACTS) .pytest_cache
