# egovel-jax. `make demo` and `make test` are the two commands a newcomer needs.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
CONFIG ?= cpu

.PHONY: setup test test-slow lint data train fuse evaluate bench demo clean

# Re-install whenever pyproject.toml changes; the stamp keeps repeated `make test` fast.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev,bench]'
	touch $(STAMP)

setup: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

lint: $(STAMP)
	$(PY) -m ruff check egovel_jax experiments tests bench
	$(PY) -m ruff format --check egovel_jax experiments tests bench

SIM_DIR ?= data/sim
DATASET ?= $(SIM_DIR)/dataset.h5

# The default simulated set (paper's train/val/test sequences) and the training HDF5 built from
# it. Both reuse what exists; delete the folder (or pass --force to the commands) to regenerate.
data: $(STAMP)
	$(PY) -m experiments.simulate --default-set --out $(SIM_DIR)
	$(PY) -m experiments.build_dataset --root $(SIM_DIR) --out $(DATASET)

RUN_DIR ?= runs/$(CONFIG)

# Trains (or continues, after a kill) the run in $(RUN_DIR); CONFIG=paper for the paper's sizes.
train: $(STAMP)
	@test -f $(DATASET) || { echo "$(DATASET) missing: run 'make data' first"; exit 2; }
	$(PY) -m experiments.train --config $(CONFIG) --data $(DATASET) --out $(RUN_DIR) --resume

SEQ ?= outdoor0
OUT ?= results

fuse: $(STAMP)
	$(PY) -m experiments.fuse --seq $(SEQ) --checkpoint $(RUN_DIR) --out $(OUT)/fuse

evaluate: $(STAMP)
	$(PY) -m experiments.evaluate --checkpoint $(RUN_DIR) --out $(OUT)

# Set up, simulate the default data, train the CPU model, fuse outdoor0 and print its table.
demo: $(STAMP)
	$(MAKE) data
	$(MAKE) train
	$(MAKE) fuse

# Benchmark suite (about 6-9 min on 2 cores): writes bench/results.json and BENCHMARKS.md.
bench: $(STAMP)
	$(PY) -m bench.run_all --out bench/results.json --report BENCHMARKS.md

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
