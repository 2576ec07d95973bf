# The two commands a newcomer needs: `make demo` and `make test`. Both create and fill .venv.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup test lint demo bench clean

setup: $(STAMP)

# torch 2.13.0 (CPU build) goes in first, exactly pinned, so nothing later pulls a CUDA build.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[train,test]'
	touch $(STAMP)

lint: setup
	$(BIN)/ruff check .

test: lint
	$(BIN)/python -m pytest

# builds the demo map once (cached in $$SBEV_CACHE or ~/.cache/sbev), then serves it to two clients
demo: setup
	$(BIN)/sbev demo --out demo_out

bench: setup
	mkdir -p bench_out
	$(BIN)/sbev bench stereo --json bench_out/stereo.json
	$(BIN)/sbev bench bev --json bench_out/bev.json
	$(BIN)/sbev bench sim --json bench_out/sim.json
	$(BIN)/sbev bench service --json bench_out/service.json

clean:
	rm -rf $(VENV) demo_out tour_out bench_out test-artifacts .pytest_cache .ruff_cache
