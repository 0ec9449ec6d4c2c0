# coil-jax: every target that runs code depends on `install`, so on a fresh machine
# `make collect` and `make test` are the whole set-up.
SHELL := /bin/bash
.DEFAULT_GOAL := help

# Newest usable Python: 3.12 first (jax 0.11+, the GPU machine's Python), then 3.13, then 3.11.
PYTHON ?= $(shell for p in "$$(pyenv root 2>/dev/null)"/versions/3.12*/bin/python3.12 python3.12 python3.13 python3.11 python3; do \
	  "$$p" -c 'import sys; assert sys.version_info >= (3, 11)' >/dev/null 2>&1 && { echo "$$p"; break; }; done)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export JAX_PLATFORMS ?= cpu
# compiled XLA programs persist in $COIL_JAX_CACHE (default ~/.cache/coil_jax/xla)

help:
	@echo "make install      create .venv and install coil-jax (+ test extras)"
	@echo "make collect      collect a small dataset on the embedded default (CPU)"
	@echo "make train        train the policy on it"
	@echo "make test         run the test suite"
	@echo "make bench        all benchmarks (bench-sim, bench-collect, bench-train, bench-startup, bench-compile, bench-eval-compile)"

$(STAMP): pyproject.toml
	@test -n "$(PYTHON)" || { echo "no Python >= 3.11 found; set PYTHON=/path/to/python3.12"; exit 1; }
	@echo "using $(PYTHON) ($$($(PYTHON) --version))"
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	@touch $(STAMP)

install: $(STAMP)

collect: install
	$(PY) -m experiments.collect --config=experiments/configs/collect_default.py $(ARGS)

train: install
	$(PY) -m experiments.train --config=experiments/configs/train_default.py $(ARGS)

test: install
	$(PY) -m pytest -q -n 2 --dist loadfile $(ARGS)

bench-sim: install
	$(PY) -m benchmarks.bench_sim $(ARGS)

bench-collect: install
	$(PY) -m benchmarks.bench_collect $(ARGS)

bench-train: install
	$(PY) -m benchmarks.bench_train $(ARGS)

bench-startup: install
	$(PY) -m benchmarks.bench_startup $(ARGS)

bench-compile: install
	$(PY) -m benchmarks.bench_compile $(ARGS)

bench-eval-compile: install
	$(PY) -m benchmarks.bench_eval_compile $(ARGS)

bench: bench-sim bench-collect bench-train bench-startup bench-compile bench-eval-compile

clean:
	rm -rf $(VENV) .jax_cache .pytest_cache build *.egg-info

.PHONY: help install collect train test bench bench-sim bench-collect bench-train bench-startup bench-compile bench-eval-compile clean
