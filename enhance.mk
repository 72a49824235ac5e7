# enhance: Table 2 / Table 4 / Figure 1 reproduction and the training benchmark.
# Included from the root Makefile (BIN, STAMP and SCALE come from there).
# `make reproduce-table2` (SCALE=smoke by default: short, demo data + ../shared/data samples, <20 min
# on a 2-core CPU); `SCALE=full KITTI_ROOT=... TUSIMPLE_ROOT=... make reproduce-table2` for the paper's run.
RESULTS ?= results

.PHONY: reproduce-table2 reproduce-table4 figure1 bench-train enhance-test

reproduce-table2: $(STAMP)
	SCALE=$(SCALE) $(BIN)/python -m enhance.reproduce table2 --scale $(SCALE) --out $(RESULTS)

reproduce-table4: $(STAMP)
	$(BIN)/python -m enhance.reproduce table4 --out $(RESULTS)

figure1: $(STAMP)
	$(BIN)/python -m enhance.reproduce figure1 --out $(RESULTS)

bench-train: $(STAMP)
	$(BIN)/python benchmarks/bench_train.py

enhance-test: $(STAMP)
	$(BIN)/python -m pytest -q tests/test_train.py tests/test_metrics.py tests/test_export.py tests/test_enhance_cli.py
