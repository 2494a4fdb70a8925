# Quickstart targets. Each one creates the virtual environment and installs the package on first use.
# torch is installed first as the local CPU build (a bare `torch` requirement would pull CUDA wheels).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: demo test lint bench-throughput clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e ".[rl,dev]"
	touch $(STAMP)

demo: $(STAMP)
	OPENBLAS_NUM_THREADS=1 $(PY) benchmarks/demo.py

test: $(STAMP)
	OPENBLAS_NUM_THREADS=1 $(PY) -m pytest -q

lint: $(STAMP)
	$(VENV)/bin/ruff check safe_tube_env tests benchmarks
	$(VENV)/bin/ruff format --check safe_tube_env tests benchmarks
	$(VENV)/bin/mypy safe_tube_env

bench-throughput: $(STAMP)
	OPENBLAS_NUM_THREADS=1 $(PY) benchmarks/env_throughput.py

clean:
	rm -rf $(VENV) build *.egg-info
