# Quickstart targets. Each one creates the virtual environment and installs the package on first use.
# torch is installed first as the local CPU build (a bare `torch` requirement would pull CUDA wheels).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: demo scripted-demo test test-slow lint bench-throughput clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e ".[rl,dev,dask,ray]" -c constraints.txt
	touch $(STAMP)

# The main job: a short nominal-vs-tube benchmark (3 scenarios x 3 controllers x 3 seeds),
# prints the table and writes the figures to benchmarks/results/nominal_vs_tube/.
demo: $(STAMP)
	OPENBLAS_NUM_THREADS=1 $(PY) benchmarks/nominal_vs_tube.py --episodes 3 --workers 2 \
		--max-steps 300 --out benchmarks/results/nominal_vs_tube

scripted-demo: $(STAMP)
	OPENBLAS_NUM_THREADS=1 $(PY) benchmarks/demo.py

test: $(STAMP)
	OPENBLAS_NUM_THREADS=1 $(PY) -m pytest -q

test-slow: $(STAMP)
	OPENBLAS_NUM_THREADS=1 $(PY) -m pytest -q -m slow

lint: $(STAMP)
	$(VENV)/bin/ruff check safe_tube_env tests benchmarks
	$(VENV)/bin/ruff format --check safe_tube_env tests benchmarks
	$(VENV)/bin/mypy safe_tube_env tests benchmarks

bench-throughput: $(STAMP)
	OPENBLAS_NUM_THREADS=1 $(PY) benchmarks/env_throughput.py

clean:
	rm -rf $(VENV) build *.egg-info
