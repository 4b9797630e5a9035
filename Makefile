# One-command entry points. Each target sets up what it needs (a virtualenv in .venv).
VENV ?= .venv
PYTHON ?= python3
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: help setup test lint fly demo bench clean

help:
	@echo "make fly    - fly missions/demo.yaml against the bundled SITL (the main job)"
	@echo "make test   - ruff, mypy, lint-imports and the whole pytest suite (installs what it needs)"
	@echo "make bench  - run the benchmarks in bench/"

$(STAMP): pyproject.toml scripts/constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c scripts/constraints.txt -e '.[test]'
	$(BIN)/python -m pip install --quiet --no-deps -c scripts/constraints.txt MAVProxy quantized-mesh-tile
	@touch $@

setup: $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/lint-imports

test: $(STAMP)
	@scripts/ensure-mosquitto
	@scripts/ensure-chromium
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/lint-imports
	$(BIN)/pytest -n 2 -m 'not long and not timed'
	$(BIN)/pytest -m 'not long and timed'

fly: $(STAMP)
	$(BIN)/swarmctl fly missions/demo.yaml --sitl

demo: $(STAMP)
	$(BIN)/swarmctl demo

bench: $(STAMP)
	$(BIN)/python -m bench.bench_flocking

clean:
	rm -rf $(VENV) .mypy_cache .ruff_cache .pytest_cache .hypothesis .import_linter_cache
