# One venv per clone; every target installs what it needs first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test bench bench-scale reproduce docs docs-serve clean

TORCH := torch==2.13.0
TORCH_CPU_INDEX := https://download.pytorch.org/whl/cpu

# torch first, pinned, and its CPU build: a bare `torch` (pulled by SB3) would fetch a multi-GB CUDA build,
# and so does the pin itself on Linux from PyPI (its Linux wheels depend on the nvidia-* packages). So ask pip
# what the pin resolves to (a dry run reads metadata only): if that pulls no nvidia-* package (a local CPU
# wheel, as on the offline build machine, or macOS / Windows wheels), install it; otherwise install
# torch==2.13.0+cpu from PyTorch's CPU wheel index.
$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --dry-run --ignore-installed --report $(VENV)/torch-resolution.json $(TORCH)
	if $(BIN)/python -c "import json, sys; r = json.load(open('$(VENV)/torch-resolution.json')); \
	    sys.exit(any(i['metadata']['name'].lower().startswith('nvidia') for i in r['install']))"; then \
	  echo "torch: the pin resolves to a CPU build; installing $(TORCH)"; \
	  $(BIN)/pip install --quiet $(TORCH); \
	else \
	  echo "torch: the pin resolves to a CUDA build; installing $(TORCH)+cpu from $(TORCH_CPU_INDEX)"; \
	  $(BIN)/pip install --quiet "$(TORCH)+cpu" --extra-index-url $(TORCH_CPU_INDEX); \
	fi
	$(BIN)/pip install --quiet -e ".[baselines,dev,cluster,docs]"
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

# The learning targets, the paper's acceptance checks, offline deployment and ablations (about 20-40 minutes on 2 cores, most of it DMPC) -> runs/reproduce/results.md
reproduce: $(STAMP)
	OMP_NUM_THREADS=1 $(BIN)/sldmpc reproduce --out runs/reproduce

# The documentation site (MkDocs; warnings are errors) -> site/; `make docs-serve` serves it at http://127.0.0.1:8000
# (the two variables silence a banner some of the MkDocs packages print about MkDocs 2.0)
MKDOCS_ENV := NO_MKDOCS_2_WARNING=1 DISABLE_MKDOCS_2_WARNING=true

docs: $(STAMP)
	$(MKDOCS_ENV) $(BIN)/mkdocs build --strict --site-dir site

docs-serve: $(STAMP)
	$(MKDOCS_ENV) $(BIN)/mkdocs serve

clean:
	rm -rf $(VENV) runs site
