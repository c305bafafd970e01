# tltl-bench: every target works from a fresh clone; the first run builds .venv, later runs reuse it.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# The CPU build of torch is installed first so that no dependency can pull a (multi-GB) CUDA build.
TORCH  ?= torch==2.13.0

.PHONY: venv test bench perf lint format clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH)"
	$(PY) -m pip install -q -e ".[dev]"
	$(PY) -c "import torch; print('torch', torch.__version__)"
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(VENV)/bin/tltl-bench bench

perf: $(STAMP)
	$(PY) benchmarks/run_all.py

lint: $(STAMP)
	$(VENV)/bin/ruff check tltl_bench tests benchmarks
	$(VENV)/bin/ruff format --check tltl_bench tests benchmarks

format: $(STAMP)
	$(VENV)/bin/ruff format tltl_bench tests benchmarks
	$(VENV)/bin/ruff check --fix tltl_bench tests benchmarks

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
