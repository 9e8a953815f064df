# make demo  - the milliAmpere crossing as a fleet of processes (runs/up/), then every case of the
#              paper with Table I beside the paper's and Figs. 2-4 (runs/paper/)
# make test  - lint (ruff) and the test suite
# make bench - allocation QP against CVXPY, and the simulator's real-time factor
# make bench-scale - 4 to 32 vessels as processes at 1x (about 6 minutes)
# Each target creates or reuses .venv and installs the project into it from pyproject.toml.

PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-dev
BENCH_STAMP := $(VENV)/.installed-bench

.PHONY: demo test lint bench bench-scale clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

$(BENCH_STAMP): $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[dev,bench]'
	touch $(BENCH_STAMP)

demo: $(STAMP)
	$(BIN)/fleet up crossing-milliampere --clock lockstep --out runs/up
	$(BIN)/fleet paper --out runs/paper

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

test: lint
	$(BIN)/python -m pytest

bench: $(BENCH_STAMP)
	$(BIN)/fleet bench allocation
	$(BIN)/fleet bench sim

bench-scale: $(STAMP)
	$(BIN)/fleet bench scale

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
