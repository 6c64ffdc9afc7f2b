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
	GSRECON_NUM_THREADS=$(THREADS) $(BIN)/python -m pytest -q -m "not slow"

test-slow: install
	GSRECON_NUM_THREADS=$(THREADS) $(BIN)/python -m pytest -q -m slow

clean:
	rm -rf runs/ .pytest_cache
