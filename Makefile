# The two set-up commands of the README: `make demo` and `make test`.
# Both start from a fresh clone: they create .venv, install gsrecon and its
# system libraries, then run.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.gsrecon-installed
# CesiumJS for the viewer (package.json, package-lock.json): node_modules/cesium/Build/Cesium
NODE_STAMP := node_modules/.gsrecon-installed
# Threads for torch/numpy work; override with `make test THREADS=4`.
THREADS ?= 2
# torch goes in first, so that the project's `torch>=2.5` is already met: 2.13.0 has a CPU build on
# these machines' disk (/opt/wheels, about 1 GB installed, against 5.5 GB for a CUDA build).
# Elsewhere pip takes it from PyPI; `make install TORCH=torch` takes the newest.
TORCH ?= torch==2.13.0

.PHONY: demo test test-slow sysdeps install clean

sysdeps:
	@bash tools/install_sysdeps.sh

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q '$(TORCH)'
	$(BIN)/python -m pip install -q -e '.[test]'
	@touch $(STAMP)

$(NODE_STAMP): package.json package-lock.json
	npm ci --no-audit --no-fund --loglevel=error
	@touch $(NODE_STAMP)

install: sysdeps $(STAMP) $(NODE_STAMP)

demo: install
	GSRECON_NUM_THREADS=$(THREADS) $(BIN)/gsrecon run --config configs/demo.yaml --out runs/demo

test: install
	$(BIN)/lint-imports
	GSRECON_NUM_THREADS=$(THREADS) GSRECON_REQUIRE_BROWSER=1 $(BIN)/python -m pytest -q -m "not slow"

test-slow: install
	GSRECON_NUM_THREADS=$(THREADS) $(BIN)/python -m pytest -q -m slow

clean:
	rm -rf runs/ .pytest_cache

# Reproduce models/treeseg-synth.{onnx,pt} and its model card figures (about 25 minutes on 2 cores).
.PHONY: treeseg-model
treeseg-model: install
	GSRECON_NUM_THREADS=$(THREADS) $(BIN)/python tools/make_treeseg_data.py --seeds 100-115 --out data/treeseg
	rm -rf runs/treeseg
	GSRECON_NUM_THREADS=$(THREADS) $(BIN)/python train/treeseg.py fit --config configs/treeseg.yaml --trainer.enable_progress_bar false
	GSRECON_NUM_THREADS=$(THREADS) $(BIN)/python tools/ship_treeseg.py runs/treeseg --out models/treeseg-synth
	GSRECON_NUM_THREADS=$(THREADS) $(BIN)/python tools/eval_treeseg.py --model models/treeseg-synth.onnx --seeds 900-903 --out models/treeseg-synth.eval.json

# Reproduce models/treeseg-real.{onnx,pt}, its model card figures and docs/bench/treeseg_real.json (about
# 20 minutes on 2 cores): the synthetic towns, the fine-tuned model (configs/treeseg-real.yaml), the
# real-only model beside it (same config, no synthetic weights or towns), the synthetic test and the Swiss
# test tiles. Needs ../shared/data/detectree_swiss. The detectree anchor: `make treeseg-anchor` first.
.PHONY: treeseg-real-model treeseg-anchor
SWISS := ../shared/data/detectree_swiss
treeseg-real-model: install
	GSRECON_NUM_THREADS=$(THREADS) $(BIN)/python tools/make_treeseg_data.py --seeds 100-115 --out data/treeseg
	rm -rf runs/treeseg-real runs/treeseg-real-only
	GSRECON_NUM_THREADS=$(THREADS) $(BIN)/python train/treeseg.py fit --config configs/treeseg-real.yaml --trainer.enable_progress_bar false
	GSRECON_NUM_THREADS=$(THREADS) $(BIN)/python tools/ship_treeseg.py runs/treeseg-real --out models/treeseg-real
	GSRECON_NUM_THREADS=$(THREADS) $(BIN)/python train/treeseg.py fit --config configs/treeseg-real.yaml \
	  --data.roots '[]' --model.init_from null --data.real_fraction 0 --trainer.default_root_dir runs/treeseg-real-only \
	  --trainer.logger.init_args.save_dir runs/treeseg-real-only --trainer.enable_progress_bar false
	GSRECON_NUM_THREADS=$(THREADS) $(BIN)/python tools/ship_treeseg.py runs/treeseg-real-only --out runs/treeseg-real-only/model
	GSRECON_NUM_THREADS=$(THREADS) $(BIN)/python tools/eval_treeseg.py --model models/treeseg-real.onnx --seeds 900-903 --out models/treeseg-real.eval.json
	GSRECON_NUM_THREADS=$(THREADS) $(BIN)/python tools/bench_treeseg_real.py --model synthetic=models/treeseg-synth.onnx \
	  --model fine-tuned=models/treeseg-real.onnx --model real-only=runs/treeseg-real-only/model.onnx \
	  $$(test -d runs/detectree && echo --detectree runs/detectree) --lidar-labels --json docs/bench/treeseg_real.json

# detectree (GPL-3.0) in an environment of its own, never a dependency: its masks of the Swiss test tiles
treeseg-anchor:
	test -x .venv-detectree/bin/python || $(PYTHON) -m venv .venv-detectree
	.venv-detectree/bin/python -m pip install -q detectree
	.venv-detectree/bin/python tools/detectree_anchor.py --data $(SWISS) --out runs/detectree
