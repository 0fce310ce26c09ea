# Quick start: `make demo` (set up, run the main job) and `make test` (set up, run every test).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
FIXTURES ?= ../shared/fixtures

.PHONY: setup demo offline test test-fast lint bench clean

$(BIN)/semmap: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	@touch $@

setup: $(BIN)/semmap

# The service with a simulated robot patrolling building 1 (oracle detections); Ctrl-C stops it.
demo: setup
	$(BIN)/semmap import paper $(FIXTURES)/paper-map1 --out out/paper-map1
	$(BIN)/semmap demo

# The offline jobs: real-data checks and a one-building evaluation.
offline: setup
	$(BIN)/semmap rgbd $(FIXTURES)/redwood-rgbd --out out/redwood-map
	$(BIN)/semmap eval --seeds 1 --workers 1 --json out/eval-seed1.json

test: setup
	$(BIN)/ruff check engine app tests
	$(BIN)/mypy
	$(BIN)/pytest

# Everything not marked slow: the quick check while working.
test-fast: setup
	$(BIN)/ruff check engine app tests
	$(BIN)/pytest -m "not slow" -q

bench: setup
	$(BIN)/semmap bench engine --json out/bench-engine.json
	$(BIN)/semmap bench ingest --json out/bench-ingest.json

clean:
	rm -rf $(VENV) out .pytest_cache .mypy_cache .ruff_cache
