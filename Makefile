# Quickstart targets: `make serve` (set up + run the service), `make test` (set up + run the tests).
# Every install comes from the lock files: uv.lock (runtime + dev, all tools) and
# tools/uv.lock (uv itself, hash-pinned). Refresh them with `make lock`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
TOOLS := .tools
UV := $(TOOLS)/bin/uv
export UV_PROJECT_ENVIRONMENT := $(VENV)
export UV_PYTHON := $(PY)
export UV_PYTHON_DOWNLOADS := never
export UV_NO_PROGRESS := 1
# Byte-compile what uv installs: this machine (and many CI images) sets
# PYTHONDONTWRITEBYTECODE, so without it every process compiles every module again
# (~0.25 s of each CLI call).
export UV_COMPILE_BYTECODE := 1
PKGS := kinematics calibration devices service workers clients migrations

.PHONY: setup setup-runtime serve test test-all lint lock lock-check fuzz chaos bench

$(UV): tools/uv.lock
	$(PY) -m venv $(TOOLS)
	$(TOOLS)/bin/pip install -q --require-hashes --no-deps -r tools/uv.lock
	touch $(UV)

$(VENV)/.dev: $(UV) uv.lock pyproject.toml
	$(UV) sync --locked --extra dev -q
	touch $@

# The project's own modules, compiled afresh when their sources change (see above).
.PHONY: bytecode
bytecode: $(VENV)/.dev
	$(BIN)/python -m compileall -q $(PKGS)

setup: bytecode


# Runtime dependencies only (what the Dockerfile installs too).
setup-runtime: $(UV)
	$(UV) sync --locked -q

serve: bytecode
	$(BIN)/parcal serve --with-controller-sim

# Fails when pyproject.toml and uv.lock disagree.
lock-check: $(UV)
	$(UV) lock --check

# Refresh every lock: the project's (uv.lock), uv's own and the Dockerfile's build backend.
lock: $(UV)
	$(UV) lock --upgrade
	$(UV) pip compile tools/uv.in --upgrade --generate-hashes --universal -q -o tools/uv.lock
	$(UV) pip compile tools/build.in --upgrade --generate-hashes --universal -q -o tools/build.lock

test: bytecode lock-check
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/lint-imports
	$(BIN)/pytest -n 4 --dist loadgroup -q -m "not extended"

# Everything, the `extended` tests too (long checks that a bench or `make fuzz` also
# measures: the Dockerfile build, compose processes, lossy-link and Monte Carlo studies).
test-all: bytecode lock-check
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/lint-imports
	$(BIN)/pytest -n 4 --dist loadgroup -q

lint: $(VENV)/.dev
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/lint-imports


# Hypothesis at random with many examples (CI replays derandomised examples), plus a
# bounded schemathesis run against the OpenAPI document.
fuzz: $(VENV)/.dev
	HYPOTHESIS_PROFILE=fuzz $(BIN)/pytest -n 2 -q -m hypothesis -p no:cacheprovider tests
	$(BIN)/python -m bench.fuzz_api

chaos: $(VENV)/.dev
	$(BIN)/python -m bench.chaos

bench: $(VENV)/.dev
	$(BIN)/python bench/speed_vs_peers.py

# The console's screenshots in docs/img/console/, taken by its browser tests.
.PHONY: screenshots
screenshots: $(VENV)/.dev
	$(BIN)/python tools/console_screenshots.py
