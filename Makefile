# One venv per clone; every target installs what it needs first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test bench clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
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

bench: $(STAMP)
	OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 $(BIN)/python benchmarks/env_throughput.py

clean:
	rm -rf $(VENV) runs
