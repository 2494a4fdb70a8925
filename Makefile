# Quickstart targets. Each one creates the virtual environment and installs the package on first use.
# torch is installed first as the local CPU build (a bare `torch` requirement would pull CUDA wheels).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: demo scripted-demo test test-slow lint docs bench-all bench-peers bench-rl bench-status \
	bench-throughput clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e ".[rl,dev,dask,ray]" -c constraints.txt
	touch $(STAMP)

# The main job: a short nominal-vs-tube benchmark (3 scenarios x 3 controllers x 3 seeds),
# prints the table and writes it with the figures to $(DEMO_OUT)/ (ignored by git).
DEMO_OUT ?= runs/demo
demo: $(STAMP)
	OPENBLAS_NUM_THREADS=1 $(PY) benchmarks/nominal_vs_tube.py --episodes 3 --workers 2 \
		--controllers nominal tube paper-nominal paper-tube --max-steps 300 --out $(DEMO_OUT)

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
	$(VENV)/bin/lint-imports --no-cache

# API reference (Sphinx, autodoc + numpydoc), warnings are errors.
DOCS_STAMP := $(VENV)/.docs-stamp
DOCS_OUT ?= build/docs
$(DOCS_STAMP): $(STAMP)
	$(PY) -m pip install -q -e ".[docs]" -c constraints.txt
	touch $(DOCS_STAMP)

docs: $(DOCS_STAMP)
	$(PY) -m sphinx -W --keep-going -q -b html docs $(DOCS_OUT)
	@echo "API reference: $(DOCS_OUT)/index.html"

# Every number of the README's summary table that runs on the base install, on the current
# sources, into benchmarks/results/ (about an hour on 2 cores; the full nominal-vs-tube run is
# 30 min of it). The peers (Drake, pycddlib, frenetix) and the RL training have their own
# targets. Ends with the table of which results files match the current sources.
BENCH := OPENBLAS_NUM_THREADS=1 nice -n 10 $(PY)
NVT := $(BENCH) benchmarks/nominal_vs_tube.py --workers 2 --max-steps 300
bench-all: $(STAMP)
	$(BENCH) benchmarks/env_throughput.py
	$(BENCH) benchmarks/prediction_soundness.py
	$(BENCH) benchmarks/planner.py --no-anchor
	$(BENCH) benchmarks/qp_solvers.py
	$(BENCH) benchmarks/gp.py
	$(BENCH) benchmarks/shield_timing.py
	$(BENCH) benchmarks/soak.py --no-progress
	$(NVT) --episodes 300 --controllers nominal tube --gif \
		--out benchmarks/results/nominal_vs_tube_full
	$(NVT) --episodes 50 --controllers tube-oracle --no-figures \
		--out benchmarks/results/nominal_vs_tube_oracle
	$(NVT) --episodes 50 --noise strong extreme --controllers nominal tube --no-figures \
		--out benchmarks/results/nominal_vs_tube_noise
	$(BENCH) benchmarks/sensor_model.py
	$(BENCH) benchmarks/nominal_noise_sweep.py
	$(PY) benchmarks/results_status.py

# Peers (pip install -e ".[bench]"; see README): Drake's IRIS, pycddlib, frenetix. The peer
# scripts are given by path: make bench-peers DRAKE_IRIS_SCRIPT=... FRENETIX_SCRIPT=...
bench-peers: $(STAMP)
	$(BENCH) benchmarks/iris_vs_drake.py --drake-script "$(DRAKE_IRIS_SCRIPT)"
	$(BENCH) benchmarks/sets.py
	$(BENCH) benchmarks/planner.py --frenetix-script "$(FRENETIX_SCRIPT)"

# Shielded RL: PPO and SAC with and without the shield, three training seeds (hours on 2 cores).
bench-rl: $(STAMP)
	$(BENCH) benchmarks/shield_rl.py --seed 0
	$(BENCH) benchmarks/shield_rl.py --seed 1 --out benchmarks/results/shield_rl_seed1 \
		--md benchmarks/results/shield_rl_seed1.md --runs runs/shield_rl_seed1
	$(BENCH) benchmarks/shield_rl.py --seed 2 --out benchmarks/results/shield_rl_seed2 \
		--md benchmarks/results/shield_rl_seed2.md --runs runs/shield_rl_seed2
	$(PY) benchmarks/shield_rl_seeds.py benchmarks/results/shield_rl.json \
		benchmarks/results/shield_rl_seed1.json benchmarks/results/shield_rl_seed2.json \
		--png benchmarks/results/shield_rl_seeds.png

bench-status: $(STAMP)
	$(PY) benchmarks/results_status.py

bench-throughput: $(STAMP)
	OPENBLAS_NUM_THREADS=1 $(PY) benchmarks/env_throughput.py

clean:
	rm -rf $(VENV) build *.egg-info
