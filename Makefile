# tltl-bench: every target works from a fresh clone; the first run builds .venv, later runs reuse it.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# The CPU build of torch is installed first so that no dependency can pull a (multi-GB) CUDA build.
TORCH  ?= torch==2.13.0

.PHONY: venv system-deps test bench perf lint format clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH)"
	$(PY) -m pip install -q -e ".[dev,ray,clients]"
	$(PY) -c "import torch; print('torch', torch.__version__)"
	touch $(STAMP)

# Optional system packages: Graphviz (rendering automata) and headless OpenGL for MuJoCo (EGL, OSMesa).
# Best effort: needs apt-get and root; without them the tests that need these skip or fall back.
SYSTEM_PACKAGES := graphviz libegl1 libgl1-mesa-dri libgbm1 libosmesa6
system-deps:
	@if command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then \
	  missing=$$(for p in $(SYSTEM_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	  if [ -n "$$missing" ]; then \
	    echo "installing: $$missing"; \
	    apt-get install -y -qq $$missing >/dev/null 2>&1 || \
	      (apt-get update -qq >/dev/null 2>&1 && apt-get install -y -qq $$missing >/dev/null 2>&1) || \
	      echo "could not install $$missing; the tests that need them will skip"; \
	  fi; \
	else echo "system-deps: no apt-get or not root; install $(SYSTEM_PACKAGES) by hand if needed"; fi

# The suite in TEST_WORKERS processes (pytest-xdist), a test file to a process so that each file's
# module fixtures are built once; TEST_WORKERS=0 runs it in this process.
TEST_WORKERS ?= 2
test: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile

bench: $(STAMP)
	$(VENV)/bin/tltl-bench bench

perf: $(STAMP)
	$(PY) benchmarks/run_all.py

lint: $(STAMP)
	$(VENV)/bin/ruff check tltl_bench tests benchmarks examples
	$(VENV)/bin/ruff format --check tltl_bench tests benchmarks examples

format: $(STAMP)
	$(VENV)/bin/ruff format tltl_bench tests benchmarks examples
	$(VENV)/bin/ruff check --fix tltl_bench tests benchmarks examples

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
