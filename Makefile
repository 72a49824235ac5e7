# Set-up and entry points. `make demo` and `make test` work from a fresh clone.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO_OUT ?= demo_out
SCALE ?= smoke

.PHONY: venv demo test lint bench bench-synth bench-shards clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet "$(TORCH_SPEC)"
	$(BIN)/pip install --quiet -e ".[test]"
	touch $(STAMP)

venv: $(STAMP)

## The main job on built-in data: synthesise demo shards, verify, summarise, preview.
demo: $(STAMP)
	$(BIN)/weathergen synth --dataset demo --out $(DEMO_OUT)/shards --demo-frames 24 --shard-size 8 --workers 2
	$(BIN)/weathergen verify $(DEMO_OUT)/shards
	$(BIN)/weathergen inspect $(DEMO_OUT)/shards > $(DEMO_OUT)/inspect.md
	$(BIN)/weathergen preview $(DEMO_OUT)/shards --split test --frames 3 --out $(DEMO_OUT)/preview.png
	@echo "demo: shards in $(DEMO_OUT)/shards, summary $(DEMO_OUT)/inspect.md, sheet $(DEMO_OUT)/preview.png"

test: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff format --check .
	$(BIN)/ruff check .

bench-synth: $(STAMP)
	$(BIN)/pip install --quiet "albumentations==2.0.8"
	$(BIN)/python benchmarks/bench_synth.py

bench-shards: $(STAMP)
	$(BIN)/python benchmarks/bench_shards.py

bench: bench-synth bench-shards

clean:
	rm -rf $(DEMO_OUT) .pytest_cache

-include enhance.mk
