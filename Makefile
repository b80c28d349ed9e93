# The README's two commands call `make demo` and `make test`; both set everything up first.
SHELL := /bin/bash
VENV := .venv
BIN := $(VENV)/bin
ARTIFACTS ?= ./artifacts
PORT ?= 4200
POOL ?= local

.PHONY: setup demo sweep trigger-sweep test check bench lock serve pool deploy worker trigger clean

setup:
	@bash scripts/setup.sh

## The main job on the built-in synthetic dataset (demo profile).
demo: setup
	$(BIN)/nvsgrasp run --dataset synthetic --profile demo --artifacts $(ARTIFACTS)

## The demo sweep (docs/sweep.md): 2 synthetic scenes, M in {1, 3}, N in {0, 4, 16}, all four view strategies.
sweep: setup
	$(BIN)/nvsgrasp sweep --dataset synthetic --profile demo --num-scenes 2 --grid demo --artifacts $(ARTIFACTS)

## The default test suite (what CI runs), after the linter: every test, one pytest-xdist worker per
## logical CPU, each test file on one worker (its module fixtures, e.g. a shared server, run once), the
## files handed out longest first (tests/conftest.py; xdist's own reorder, by test count, is off).
PYTEST_PARALLEL ?= -n logical --dist loadfile --no-loadscope-reorder
test: setup
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q $(PYTEST_PARALLEL)

## The development loop: the linter and every test except the end-to-end ones (marker e2e: a flow run
## on a real Prefect server; the worker, Dask cluster and PostgreSQL tests). CI runs `make test`.
check: setup
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -m "not e2e" $(PYTEST_PARALLEL)

## Upgrade: re-resolve every dependency to the newest versions pyproject.toml allows and write them to
## constraints.txt (then run `make test` and commit the file). torch stays at the pinned CPU wheel.
lock:
	@test -x $(BIN)/python || python3 -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade --upgrade-strategy eager "torch==2.13.0" -e ".[dev,dask]" --config-settings editable_mode=compat
	$(BIN)/python -m pip install -q --upgrade --no-deps lpips
	@{ echo "# The versions the test suite ran on; scripts/setup.sh installs with these. Regenerate: make lock"; \
	  $(BIN)/python -m pip freeze --exclude-editable | sed -E 's/^(torch==[^+]+)\+.*/\1/' | grep -v '^nvsgrasp'; } > constraints.txt
	@echo "constraints.txt: $$(grep -vc '^#' constraints.txt) packages"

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
	PREFECT_API_URL=http://127.0.0.1:$(PORT)/api $(BIN)/prefect deployment run 'nvs-grasp/run' --watch

trigger-sweep: setup
	PREFECT_API_URL=http://127.0.0.1:$(PORT)/api $(BIN)/prefect deployment run 'nvs-grasp-sweep/sweep' --watch

clean:
	rm -rf $(ARTIFACTS) .pytest_cache
