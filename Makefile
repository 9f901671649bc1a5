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

# Two workers, one test file each at a time (module fixtures are computed once); the heaviest
# files are collected first (tests/conftest.py), so keep xdist's reordering by test count off.
test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

lint: $(STAMP)
	$(PY) -m ruff check egovel_jax experiments tests bench
	$(PY) -m ruff format --check egovel_jax experiments tests bench

SIM_DIR ?= data/sim
DATASET ?= $(SIM_DIR)/dataset.h5
CUBES ?= $(SIM_DIR)/cubes.h5
TRAIN_FRAMES ?= 20000

# The default simulated set (the paper's train/val/test sequences as ADC files) and its frame
# HDF5 (validation frames fit the sources' noise models), then the training set: $(TRAIN_FRAMES)
# frames of network input simulated straight into HDF5, one randomised simulator per sequence
# (about 11 GB and 55 min on 2 cores for 20,000 + 2,000 frames). All reuse what exists; delete
# the files (or pass --force to the commands) to regenerate. A stopped cube build continues.
data: $(STAMP)
	$(PY) -m experiments.simulate --default-set --out $(SIM_DIR)
	$(PY) -m experiments.build_dataset --root $(SIM_DIR) --out $(DATASET)
	$(PY) -m experiments.simulate_cubes --out $(CUBES) --train-frames $(TRAIN_FRAMES)

RUN_DIR ?= runs/$(CONFIG)

# Trains (or continues, after a kill) the run in $(RUN_DIR); CONFIG=paper for the paper's sizes.
train: $(STAMP)
	@test -f $(CUBES) || { echo "$(CUBES) missing: run 'make data' first"; exit 2; }
	@test -f $(DATASET) || { echo "$(DATASET) missing: run 'make data' first"; exit 2; }
	$(PY) -m experiments.train --config $(CONFIG) --data $(CUBES) --calibration-data $(DATASET) \
		--out $(RUN_DIR) --resume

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
