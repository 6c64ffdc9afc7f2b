# The two set-up commands of the README: `make demo` and `make test`.
# Both start from a fresh clone: they create .venv, install gsrecon and its
# system libraries, then run.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.gsrecon-installed
# Threads for torch/numpy work; override with `make test THREADS=4`.
THREADS ?= 2

.PHONY: demo test test-slow sysdeps install clean

sysdeps:
	@bash tools/install_sysdeps.sh

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	@touch $(STAMP)

install: sysdeps $(STAMP)

demo: install
	GSRECON_NUM_THREADS=$(THREADS) $(BIN)/gsrecon run --config configs/demo.yaml --out runs/demo

test: install
	$(BIN)/lint-imports
	GSRECON_NUM_THREADS=$(THREADS) $(BIN)/python -m pytest -q -m "not slow"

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
