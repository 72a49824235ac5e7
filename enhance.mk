# enhance: the paper's tables (the `paper` application: paper/cli.py) and the benchmarks.
# Included from the root Makefile (BIN, STAMP and SCALE come from there).
# `make reproduce-table2` (SCALE=smoke by default: short, demo data + ../shared/data samples, <20 min
# on a 2-core CPU; SCALE=cpu: the same data larger, every model trained twice (seeds 0 and 1), <2 h);
# `SCALE=full KITTI_ROOT=... TUSIMPLE_ROOT=... make reproduce-table2` for the paper's run.
# Each target is `python -m paper TABLE ...` (= `enhance reproduce TABLE ...`); the tables are
# written to $(RESULTS) as TABLE.md, TABLE.json, TABLE.csv and PNG figures.
RESULTS ?= results
REPRODUCE := $(BIN)/python -m paper

.PHONY: reproduce-table2 reproduce-table4 figure1 bench-train bench-infer bench-backends bench-bounds enhance-test
.PHONY: reproduce-table3 reproduce-table5 tasks-test

reproduce-table2: $(STAMP)
	$(REPRODUCE) table2 --scale $(SCALE) --out $(RESULTS)

# Tables 3 and 5 (paper/tasks.py): task metrics and the ablation. SCALE=smoke: demo data,
# Table 2's demo runs when present (else short plain runs), lane + depth task nets pre-trained on the
# clean frames, task-driven fine-tuning, <30 min on a 2-core CPU; SCALE=cpu: the same at 256 x 128
# from SCALE=cpu Table 2's seed-0 runs, longer, every test frame, the two tasks side by side (one
# core each), ~75 min for both tables; stages are cached under
# $(RESULTS)/work-tasks-$(SCALE), so table5 after table3 only adds what it needs.
reproduce-table3: $(STAMP)
	$(REPRODUCE) table3 --scale $(SCALE) --out $(RESULTS)

reproduce-table5: $(STAMP)
	$(REPRODUCE) table5 --scale $(SCALE) --out $(RESULTS)

reproduce-table4: $(STAMP)
	$(REPRODUCE) table4 --out $(RESULTS)

figure1: $(STAMP)
	$(REPRODUCE) figure1 --out $(RESULTS)

# BENCH_TRAIN_ARGS: e.g. "--crop 128 --train-precisions fp32 --steps 1" (what `make bench` runs)
bench-train: $(STAMP)
	$(BIN)/python benchmarks/bench_train.py $(BENCH_TRAIN_ARGS)

# Inference latency / peak memory (eager and fused deploy form) at 1024x512 and training throughput
# of every model beside this machine's measured GEMM rate, with the enhancer issue's targets
# checked; writes benchmarks/bench_infer.md. BENCH_INFER_ARGS: e.g. "--threads 2 --tile 512".
bench-infer: $(STAMP)
	$(BIN)/python benchmarks/bench_infer.py --md benchmarks/bench_infer.md \
		--json benchmarks/bench_infer.json $(BENCH_INFER_ARGS)

# The CPU backends side by side (~25-40 min on a 2-core CPU): eager, fused, fused + streamed
# PyTorch, onnxruntime and OpenVINO (the [openvino] extra) for ours33, ours71 and PReNet at
# 1024x512, one thread and all threads, in one run; writes benchmarks/bench_infer_backends.md
bench-backends: $(STAMP)
	$(BIN)/python benchmarks/bench_infer.py --models ours33,ours71,prenet --no-train \
		--threads 1,all --forms eager,deploy,stream,onnxruntime,openvino --steps 1 \
		--md benchmarks/bench_infer_backends.md --json benchmarks/bench_infer_backends.json \
		$(BENCH_BACKENDS_ARGS)

# Streamed inference against its own kernels (~3 min): each model's kernel-time floor and line
# buffers beside PReNet's; writes benchmarks/bench_bounds.md
bench-bounds: $(STAMP)
	$(BIN)/python benchmarks/bench_bounds.py --md benchmarks/bench_bounds.md

enhance-test: $(STAMP)
	$(BIN)/python -m pytest -q tests/test_train.py tests/test_metrics.py tests/test_export.py tests/test_enhance_cli.py

tasks-test: $(STAMP)
	$(BIN)/python -m pytest -q tests/test_tasks.py tests/test_fie.py tests/test_lane_metric.py tests/test_taskdriven_train.py
