# Set-up and entry points. `make demo` and `make test` work from a fresh clone.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO_OUT ?= demo_out
SCALE ?= smoke

.PHONY: venv demo test test-fast mutate lint faults bench bench-synth bench-online bench-shards bench-memory bench-io bench-dask bench-ddp bench-depth clean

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

# The suite in TEST_WORKERS processes (pytest-xdist), one torch thread each (tests/conftest.py).
TEST_WORKERS ?= 2
test: $(STAMP)
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS)

test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) -m "not slow"

## Mutation check (benchmarks/mutate.py): 93 deliberate bugs, each run against the tests that
## should catch it in a scratch copy of the tree; prints a killed/survived table (~20 min, one
## process).  MUTATE_ARGS="--only drops,onnx" for a subset, "--list" to see them.
mutate: $(STAMP)
	$(BIN)/python benchmarks/mutate.py $(MUTATE_ARGS)

## Style and types (run by .ci/run after the tests): ruff on the whole tree, mypy on runkit and weathergen.
lint: $(STAMP)
	$(BIN)/ruff format --check .
	$(BIN)/ruff check .
	$(BIN)/mypy runkit weathergen

.PHONY: typecheck
typecheck: $(STAMP)
	$(BIN)/mypy runkit weathergen

## Fault injection (benchmarks/faults.py, ~5 min on 2 cores): kill -9, flipped bytes, a full disk,
## two runs in one folder, Ctrl-C, a damaged log, a path-escaping manifest (~1 min), then a byte-flip
## sweep over every region of a shard (benchmarks/flipsweep.py, ~4 min); tables -> benchmarks/FAULTS.md
faults: $(STAMP)
	$(BIN)/python benchmarks/faults.py

## Monocular depth against LiDAR (benchmarks/bench_depth.py, ~15 s): the scan-less depth paths
## (flat road, ground prior, a learned model with DEPTH_ARGS="--depth-model FILE.onnx", the
## alignment check) on the shared KITTI frames with a scan, scan unused -> benchmarks/bench_depth.md,
## one PNG per frame in bench_depth_out/. DEPTH_ARGS="--size 1024x512" as synth resizes them.
bench-depth: $(STAMP)
	$(BIN)/python benchmarks/bench_depth.py $(DEPTH_ARGS)

bench-synth: $(STAMP)
	$(BIN)/pip install --quiet "albumentations==2.0.8"
	$(BIN)/python benchmarks/bench_synth.py

## Weather on the fly (benchmarks/bench_online.py, ~3 min): images/s per DataLoader worker of the
## transform and of `enhance train --online`'s dataset beside the ours33 training step (crop 128,
## batch 8) and albumentations' rain+fog+spatter chain -> benchmarks/bench_online.md.
## ONLINE_ARGS="--frames 2 --repeat 1" for a shorter run.
bench-online: $(STAMP)
	$(BIN)/pip install --quiet "albumentations==2.0.8"
	$(BIN)/python benchmarks/bench_online.py $(ONLINE_ARGS)

bench-shards: $(STAMP)
	$(BIN)/python benchmarks/bench_shards.py

bench-memory: $(STAMP)
	$(BIN)/python benchmarks/bench_memory.py --frames $(or $(MEMORY_FRAMES),1000)

bench-io: $(STAMP)
	$(BIN)/python benchmarks/bench_io.py

bench-dask: $(STAMP)
	$(BIN)/python benchmarks/bench_dask.py

bench-ddp: $(STAMP)
	$(BIN)/python benchmarks/bench_ddp.py

## Every benchmark (synth, shards, memory, train, ddp, io, dask) through benchmarks/run_all.py,
## which writes benchmarks/RESULTS.md: ~15-20 min on a 2-core CPU. QUICK=1: the short variant of
## each (~3 min); MEMORY_FRAMES=N: fewer frames for the memory run; BENCH_ARGS="--device cuda"
## for GPU training figures, BENCH_ARGS="--only ddp,dask" for a subset.
bench: $(STAMP)
	$(BIN)/pip install --quiet "albumentations==2.0.8"
	$(BIN)/python benchmarks/run_all.py $(if $(QUICK),--quick) \
		$(if $(MEMORY_FRAMES),--memory-frames $(MEMORY_FRAMES)) $(BENCH_ARGS)

clean:
	rm -rf $(DEMO_OUT) .pytest_cache

-include enhance.mk
