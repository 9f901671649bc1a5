# egovel-jax. `make demo` and `make test` are the two commands a newcomer needs.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
CONFIG ?= cpu

.PHONY: setup test test-slow lint data train fuse evaluate bench demo demo-data demo-train demo-fuse clean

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
VAL_FRAMES ?= 2000
CUBE_SEQ_SECONDS ?= 40
DURATION_SCALE ?= 1

# The default simulated set (the paper's train/val/test sequences as ADC files) and its frame
# HDF5 (validation frames fit the sources' noise models), then the training set: $(TRAIN_FRAMES)
# frames of network input simulated straight into HDF5, one randomised simulator per sequence
# (11.5 GB and 15 min on 2 cores for 20,000 + 2,000 frames, measured while the machine also ran
# other work). All reuse what exists; delete the files (or pass --force to the commands) to
# regenerate. A stopped cube build continues.
data: $(STAMP)
	$(PY) -m experiments.simulate --default-set --duration-scale $(DURATION_SCALE) --out $(SIM_DIR)
	$(PY) -m experiments.build_dataset --root $(SIM_DIR) --out $(DATASET)
	$(PY) -m experiments.simulate_cubes --out $(CUBES) --train-frames $(TRAIN_FRAMES) \
		--val-frames $(VAL_FRAMES) --duration $(CUBE_SEQ_SECONDS)

RUN_DIR ?= runs/$(CONFIG)
EPOCHS ?=

# Trains (or continues, after a kill) the run in $(RUN_DIR); CONFIG=paper for the paper's sizes.
train: $(STAMP)
	@test -f $(CUBES) || { echo "$(CUBES) missing: run 'make data' first"; exit 2; }
	@test -f $(DATASET) || { echo "$(DATASET) missing: run 'make data' first"; exit 2; }
	$(PY) -m experiments.train --config $(CONFIG) --data $(CUBES) --calibration-data $(DATASET) \
		--out $(RUN_DIR) --resume $(if $(EPOCHS),--epochs $(EPOCHS))

SEQ ?= outdoor0
OUT ?= results

# Sequences are looked up under $(SIM_DIR) (as simulated there by `make data`).
fuse: $(STAMP)
	EGOVEL_SIM_DATA=$(SIM_DIR) $(PY) -m experiments.fuse --seq $(SEQ) --checkpoint $(RUN_DIR) \
		--out $(OUT)/fuse

evaluate: $(STAMP)
	EGOVEL_SIM_DATA=$(SIM_DIR) $(PY) -m experiments.evaluate --checkpoint $(RUN_DIR) --out $(OUT)

# The whole chain at a newcomer's size, in its own folders (9.3 min and about 5 GB on 2 cores,
# after the setup): the default set at 15 % of its lengths, 1,600 + 200 training cubes in 10 s
# sequences, five epochs of the CPU model (its validation MAE beats predicting the training
# mean in x, y and z, in y and z by 4-7 mm/s), then outdoor0 fused and its table printed. It
# shows the pipeline working, not the accuracy: that needs `make data` and `make train`.
DEMO_DIR ?= data/demo
DEMO_RUN ?= runs/demo
DEMO_OUT ?= results/demo
DEMO := SIM_DIR=$(DEMO_DIR) RUN_DIR=$(DEMO_RUN) OUT=$(DEMO_OUT) DURATION_SCALE=0.15 \
	TRAIN_FRAMES=1600 VAL_FRAMES=200 CUBE_SEQ_SECONDS=10 EPOCHS=5 CONFIG=cpu

demo-data: $(STAMP)
	$(MAKE) data $(DEMO)

demo-train: $(STAMP)
	$(MAKE) train $(DEMO)

demo-fuse: $(STAMP)
	$(MAKE) fuse $(DEMO)

demo: demo-data demo-train demo-fuse

# Benchmark suite (about 6-9 min on 2 cores): writes bench/results.json and BENCHMARKS.md.
bench: $(STAMP)
	$(PY) -m bench.run_all --out bench/results.json --report BENCHMARKS.md

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
