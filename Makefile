# hgcrn-jax: every target installs what it needs into .venv first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DATA ?= data/sim
PROC ?= data/processed
PRESET ?= tiny
RUN ?= runs/default
SIM_ARGS ?=
FORMAT ?= av2
PREP_ARGS ?=
TRAIN_ARGS ?=
export PYTHONUNBUFFERED := 1
# XLA's host buffers on transparent huge pages (src/hgcrn_jax/hostenv.py): the same numbers,
# a faster train step; glibc before 2.35 and other C libraries ignore it
export GLIBC_TUNABLES ?= glibc.malloc.hugetlb=1

.PHONY: install data data-check preprocess train eval test lint bench bench-preprocess clean \
	standard quality realism sweep behaviour diagnosis device-check

install: $(STAMP)

# uv resolves and installs the same packages as pip in seconds instead of about a minute
# (a fresh `make test` waits that much less); INSTALLER=pip installs with pip alone, for
# an index configured for pip only
INSTALLER ?= uv
$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
ifeq ($(INSTALLER),uv)
	$(BIN)/python -m pip install -q uv
	$(BIN)/python -m uv pip install -q --python $(BIN)/python -e '.[sim,dev]'
else
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[sim,dev]'
endif
	touch $@

# The embedded dataset (SUMO on real road networks, AV2 format).
# FORMAT=av1 also writes it in the Argoverse 1 layout (CSVs + city vector maps) in $(DATA)-av1.
data: $(DATA)/test/manifest.json
ifeq ($(FORMAT),av1)
	$(BIN)/python -m data_prep.to_av1 --data $(DATA) --out $(DATA)-av1
endif
$(DATA)/test/manifest.json: | $(STAMP)
	$(BIN)/python -m data_prep.simulate --out $(DATA) $(SIM_ARGS)

# Two simulations of the dataset in fresh processes (other hash seeds and worker counts, a
# busy process beside the second), compared file by file; exit 1 if any file differs.
data-check: | $(STAMP)
	$(BIN)/python -m data_prep.check_determinism --load $(SIM_ARGS)

# Padded graph shards for every split, in $(PROC)/<preset> with that preset's graph settings.
preprocess: $(PROC)/$(PRESET)/test/manifest.json
$(PROC)/%/test/manifest.json: $(DATA)/test/manifest.json | $(STAMP)
	$(BIN)/python -m data_prep.preprocess --data $(DATA) --out $(PROC)/$* --preset $* $(PREP_ARGS)

train: $(PROC)/$(PRESET)/test/manifest.json | $(STAMP)
	$(BIN)/python -m hgcrn_jax.train --data $(PROC)/$(PRESET) --preset $(PRESET) --run-dir $(RUN) $(TRAIN_ARGS)

# EVAL_SPLIT=val for AV1-format data, whose test split has no future to score.
EVAL_SPLIT ?= test
SUBMISSION ?= $(RUN)/submission_$(EVAL_SPLIT).$(if $(filter av1,$(PRESET)),h5,parquet)
eval: | $(STAMP)
	$(BIN)/python -m hgcrn_jax.eval --run-dir $(RUN) --data $(PROC)/$(PRESET) --split $(EVAL_SPLIT) \
		--plot-dir $(RUN)/figures --submission $(SUBMISSION)

# The standard recipe, the shipped model's (2.3-3.2 hours on 2 cores): a wider and deeper
# model trained three times as long on the tiny preset's graphs (the same graph settings, so
# `make preprocess`'s shards; the shards' graph hash is checked on load); its eval, its
# model folder.
STANDARD_RUN ?= runs/standard
standard: $(PROC)/tiny/test/manifest.json | $(STAMP)
	$(BIN)/python -m hgcrn_jax.train --data $(PROC)/tiny --preset standard --run-dir $(STANDARD_RUN) $(TRAIN_ARGS)
	$(BIN)/python -m hgcrn_jax.eval --run-dir $(STANDARD_RUN) --data $(PROC)/tiny --split test \
		--plot-dir $(STANDARD_RUN)/figures --submission $(STANDARD_RUN)/submission_test.parquet
	$(BIN)/python -m hgcrn_jax.package --run-dir $(STANDARD_RUN) --out $(STANDARD_RUN)/model

# The before/after table of the forecaster (experiments/results/quality.md), resumable.
quality: $(PROC)/tiny/test/manifest.json | $(STAMP)
	$(BIN)/python -m experiments.quality $(QUALITY_ARGS)

# The embedded data beside the real AV2 sample (experiments/results/data_realism.*).
realism: $(DATA)/test/manifest.json | $(STAMP)
	$(BIN)/python -m experiments.data_realism --data $(DATA)/val --real ../shared/data/av2 \
		--before experiments/results/data_realism_before.json \
		--label "embedded now (EIDM, roadside, mined)" --out experiments/results/data_realism

# The behaviour suite (experiments/results/behaviour.*): hand-made scenes for the shipped
# model and the default recipe's seeds in runs/quality that exist; BEHAVIOUR_ARGS="--runs DIR..."
behaviour: | $(STAMP)
	$(BIN)/python -m experiments.behaviour $(BEHAVIOUR_ARGS)

# Where the top mode's braking prior comes from (experiments/results/diagnosis.*): the focal
# agents of val, test (and the real sample, where ../shared has it) classified by what they
# did, the shipped model's stopping mass against how often they stop; train's mix beside them
DIAGNOSIS_REAL := $(wildcard ../shared/data/av2)
diagnosis: $(DATA)/test/manifest.json | $(STAMP)
	$(BIN)/python -m experiments.diagnosis --data $(DATA) --mix train \
		$(if $(DIAGNOSIS_REAL),--real $(DIAGNOSIS_REAL)) $(DIAGNOSIS_ARGS)

# The paper's ablations and the self-ensemble: make sweep SWEEP=modeling|components|ensemble
SWEEP ?= modeling
sweep: $(PROC)/tiny/test/manifest.json | $(STAMP)
	$(BIN)/python -m experiments.run $(SWEEP) $(SWEEP_ARGS)

# the suite in TEST_WORKERS processes (pytest-xdist): most tests wait on one core
# (compiling, SUMO, Python), so two of them at a time fill two cores; a worker that runs
# out of tests takes queued ones from the other
TEST_WORKERS ?= 2
test: $(STAMP)
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist worksteal --durations=15

lint: $(STAMP)
	$(BIN)/ruff check src data_prep experiments tests
	$(BIN)/ruff format --check src data_prep experiments tests

bench-preprocess: $(DATA)/test/manifest.json | $(STAMP)
	$(BIN)/python -m experiments.bench_preprocess --data $(DATA)

# Each benchmark writes its table (markdown + JSON) into experiments/results/ (--out).
bench: bench-preprocess $(PROC)/tiny/test/manifest.json
	$(BIN)/python -m experiments.bench_model
	$(BIN)/python -m experiments.profile_step
	$(BIN)/python -m experiments.bench_input --data $(PROC)/tiny
	$(BIN)/python -m experiments.bench_devices --data $(PROC)/tiny
	$(BIN)/python -m experiments.bench_memory --data $(PROC)/tiny
	$(BIN)/python -m experiments.bench_dtype --data $(PROC)/tiny
	$(BIN)/python -m experiments.bench_export
	$(BIN)/python -m experiments.bench_buckets --data $(PROC)/tiny/val
	$(BIN)/python -m experiments.bench_batch1 --fit $(DATA)/train
	$(BIN)/python -m experiments.bench_av1_map
	$(BIN)/python -m experiments.bench_malloc --data $(DATA)/val
	$(BIN)/python -m experiments.bench_xla_flags --data $(DATA)/val --presets standard

# The accelerator check (experiments/device_check.py): the av2 preset's train step, batch-1
# latency, segment reductions and the AV2 training time on one device, about 8 minutes on
# an H100 with DEVICE_ARGS="--device gpu" (after pip install -e '.[cuda]'); by default its
# quick mode on the CPU, which proves the script end to end.
DEVICE_ARGS ?= --quick --device cpu
device-check: | $(STAMP)
	$(BIN)/python -m experiments.device_check $(DEVICE_ARGS)

clean:
	rm -rf $(PROC) runs
