# One venv per clone; every target installs what it needs first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test bench bench-scale reproduce clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	# torch first, pinned: a bare `torch` (pulled by SB3) would fetch a multi-GB CUDA build.
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e ".[baselines,dev]"
	touch $(STAMP)

setup: $(STAMP)

# The main job: SL-DMPC online on the paper's scenario, end to end (plots, GIF, metrics in runs/paper_sim).
demo: $(STAMP)
	$(BIN)/sldmpc run --scenario paper_sim --out runs/paper_sim

test: $(STAMP)
	SDL_VIDEODRIVER=dummy SDL_AUDIODRIVER=dummy OMP_NUM_THREADS=1 $(BIN)/python -m pytest -q

# Timing figures of the README (single-threaded; run on an otherwise idle machine).
bench: $(STAMP)
	OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 $(BIN)/python benchmarks/env_throughput.py
	OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 $(BIN)/python benchmarks/controller_cost.py
	OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 $(BIN)/python benchmarks/compare_cost.py

# Formations of 8 to 100,000 robots: build time, env step, SL-DMPC deployed/online, LQR, peak memory (a few minutes)
bench-scale: $(STAMP)
	OMP_NUM_THREADS=1 $(BIN)/python benchmarks/scale.py --plot docs/scale.png

# The learning targets, the paper's acceptance checks, offline deployment and ablations (about 16 minutes on 2 cores) -> runs/reproduce/results.md
reproduce: $(STAMP)
	OMP_NUM_THREADS=1 $(BIN)/sldmpc reproduce --out runs/reproduce

clean:
	rm -rf $(VENV) runs
