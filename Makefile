# Every target works from a fresh clone: the ones that run Python depend on the virtual environment.
PYTHON_BOOT ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: help install sample preprocess train evaluate demo test bench lint clean ring-road ablations table1 gpu-wheels \
	gpu-check benchmark-data

help: ## list the targets
	@grep -E '^[a-z0-9-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  %-12s %s\n", $$1, $$2}'

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON_BOOT) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade "pip>=24,<27"
	$(PY) -m pip install --quiet -c constraints.txt -e ".[dev]"
	touch $(STAMP)

install: $(STAMP) ## create .venv and install the project with dev extras (pinned by constraints.txt)

# The generator writes this file last: its presence means a complete sample.
SAMPLE := data/sample/nuplan/maps/nuplan-maps-v1.0.json

sample: $(STAMP) ## write the Lyft and nuPlan sample datasets to data/sample/
	$(PY) -m pipelines.sample

$(SAMPLE): | $(STAMP)
	$(PY) -m pipelines.sample

preprocess: $(STAMP) | $(SAMPLE) ## convert both sample datasets to Parquet shards in data/shards (Hydra overrides: ARGS="...")
	$(PY) -m pipelines.preprocess $(ARGS)

SHARDS := data/shards/lyft/train/manifest.json

$(SHARDS): | $(SAMPLE)
	$(PY) -m pipelines.preprocess

benchmark-data: $(STAMP) | $(SHARDS) ## the benchmark splits beside the sample (Lyft test.zarr 500 scenes, nuPlan splits/test 60 logs x 5), converted
	$(PY) -m pipelines.sample.benchmark
	$(PY) -m pipelines.preprocess 'dataset.splits=[test]'

# What make train trains on each sample (docs/learning.md); TRAIN="" trains the default (paper-size) config.
TRAIN ?= experiment=sample_cpu

# The two runs train side by side, a core each (conf/train.yaml's threads: 1; each run's result is the same either
# way): nuPlan's in the background, its output in TRAIN_LOG, Lyft's in front with its progress bar; the target
# fails if either run fails, and an interrupt stops both (a background job of a script ignores Ctrl-C, hence the
# trap). TRAIN_PARALLEL=0 trains one after the other (a one-core machine gains nothing).
TRAIN_PARALLEL ?= 1
TRAIN_LOG := outputs/train/nuplan_make_train.log

train: $(STAMP) | $(SHARDS) ## train PhysVarMix (sample_cpu size) on the Lyft and on the nuPlan sample, one run each, side by side (ARGS="...")
ifeq ($(TRAIN_PARALLEL),0)
	$(PY) train.py $(TRAIN) dataset=lyft $(ARGS)
	$(PY) train.py $(TRAIN) dataset=nuplan $(ARGS)
else
	@mkdir -p $(dir $(TRAIN_LOG))
	@echo "nuPlan trains beside Lyft, its output in $(TRAIN_LOG); Lyft's below"
	@$(PY) train.py $(TRAIN) dataset=nuplan $(ARGS) > $(TRAIN_LOG) 2>&1 & nuplan=$$!; \
	trap 'kill $$nuplan 2>/dev/null' INT TERM EXIT; \
	$(PY) train.py $(TRAIN) dataset=lyft $(ARGS); lyft=$$?; \
	wait $$nuplan; status=$$?; trap - INT TERM EXIT; \
	echo "nuPlan (exit status $$status), the end of $(TRAIN_LOG):"; tr '\r' '\n' < $(TRAIN_LOG) | tail -n 2; \
	test $$lyft -eq 0 && test $$status -eq 0
endif

# The newest checkpoint of a dataset's training runs; CKPT=... / CKPT_NUPLAN=... override.
latest_ckpt = $(shell ls -t outputs/train/$(1)/*/checkpoints/last.ckpt 2>/dev/null | head -1)
CKPT ?= $(call latest_ckpt,lyft)
CKPT_NUPLAN ?= $(call latest_ckpt,nuplan)
# Scenes per dataset for make evaluate (the first by id); "null" evaluates them all.
EVAL_SCENES ?= 10

evaluate: $(STAMP) ## closed- and open-loop evaluation of each sample's newest checkpoint, beside the reference policies
	@test -n "$(CKPT)" || { echo "error: no checkpoint under outputs/train/lyft: run make train first (or CKPT=...)" >&2; exit 1; }
	@test -n "$(CKPT_NUPLAN)" || { echo "error: no checkpoint under outputs/train/nuplan: run make train first (or CKPT_NUPLAN=...)" >&2; exit 1; }
	$(PY) evaluate.py ckpt=$(CKPT) dataset=lyft num_scenes=$(EVAL_SCENES) $(ARGS)
	$(PY) evaluate.py ckpt=$(CKPT) dataset=lyft mode=open_loop $(ARGS)
	$(PY) evaluate.py ckpt=$(CKPT_NUPLAN) dataset=nuplan num_scenes=$(EVAL_SCENES) $(ARGS)
	$(PY) evaluate.py ckpt=$(CKPT_NUPLAN) dataset=nuplan mode=open_loop $(ARGS)

ablations: $(STAMP) | $(SHARDS) ## train + evaluate the 13 Table 2 rows x seeds 0,1,2 (sample_cpu size, seed by seed; a rerun resumes), print Table 2 (ARGS="...")
	$(PY) -m pipelines.tables.make_table2 $(ARGS)

table1: $(STAMP) | $(SHARDS) ## train + evaluate every Table 1 row on the platform x seeds 0,1,2 (sample_cpu size), print Table 1 (ARGS="...")
	$(PY) -m pipelines.tables.make_table1 $(ARGS)

ring-road: $(STAMP) ## the ring-road toy experiment (paper appendix): outputs/ring_road/<timestamp>/
	$(PY) -m pipelines.ring_road

demo: sample preprocess train ## the whole main job on the sample: sample, preprocess, one sample_cpu run per dataset, evaluation
	$(MAKE) evaluate

test: $(STAMP) ## run the test suite
	$(PY) -m pytest

# make bench also converts a generated set at 1x, 2x and 4x (200 Lyft scenes + 24 nuPlan logs at 1x, three
# conversions each: 15-20 minutes on the shared 2-core machine, docs/shards.md); QUICK=1 leaves that out.
# PREPROCESS_BENCH_ARGS="..." passes options to python -m pipelines.tools.preprocess_bench.
bench: $(STAMP) ## run the benchmarks and write JSON to outputs/bench/ (QUICK=1: without preprocessing at scale)
	$(PY) -m pipelines.tools.bench
	$(if $(QUICK),,$(PY) -m pipelines.tools.preprocess_bench $(PREPROCESS_BENCH_ARGS))

# GPU nodes: their own Python with CUDA torch; the project's packages a GPU image may lack come as wheels made by
# make gpu-wheels (on a machine that reaches the registry) and are installed, only where missing, into GPU_SITE.
GPU_PYTHON ?= $(if $(wildcard $(PY)),$(PY),python3)
GPU_WHEELS := outputs/gpu-wheels
GPU_SITE := outputs/gpu-site
GPU_PACKAGES := hydra-core zarr wandb shapely pyogrio
GPU_PLATFORM := --only-binary=:all: --python-version 3.12 --implementation cp --platform manylinux_2_28_x86_64 \
	--platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64

gpu-wheels: $(STAMP) ## download the wheels make gpu-check needs on a GPU node without registry (CPython 3.12, x86-64 Linux)
	rm -rf $(GPU_WHEELS) && mkdir -p $(GPU_WHEELS)
	@# hydra's antlr4 runtime 4.9 is published as an sdist only: build its pure-Python wheel here
	$(PY) -m pip wheel --quiet --no-deps -c constraints.txt antlr4-python3-runtime -w $(GPU_WHEELS)
	$(PY) -m pip download --quiet $(GPU_PLATFORM) -c constraints.txt --find-links $(GPU_WHEELS) -d $(GPU_WHEELS) \
		$(GPU_PACKAGES)
	@echo "$(GPU_WHEELS): $$(ls $(GPU_WHEELS) | wc -l) wheels; copy the folder into the project on the GPU node"

gpu-check: ## on a GPU node: bf16 training steps, closed-loop evaluation, loader and FLOP figures as one JSON line
	@site=; if ! $(GPU_PYTHON) -c "import hydra, zarr, wandb, shapely, pyogrio" 2>/dev/null && test -d $(GPU_WHEELS); then \
	  site=$(CURDIR)/$(GPU_SITE); \
	  missing=$$(for whl in $(GPU_WHEELS)/*.whl; do name=$$(basename $$whl | cut -d- -f1); \
	    PYTHONPATH=$$site $(GPU_PYTHON) -c "import importlib.metadata as m, sys; m.version(sys.argv[1])" $$name \
	      2>/dev/null || echo $$whl; done); \
	  test -z "$$missing" || $(GPU_PYTHON) -m pip install --quiet --no-index --no-deps --upgrade --target $$site \
	    $$missing || exit 1; \
	fi; \
	PYTHONPATH=$${site:+$$site:}$$PYTHONPATH $(GPU_PYTHON) -m pipelines.tools.gpu_check $(ARGS)

lint: $(STAMP) ## ruff
	$(VENV)/bin/ruff check .

clean: ## remove generated data, outputs and the virtual environment
	rm -rf $(VENV) data/sample data/shards outputs .pytest_cache
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
