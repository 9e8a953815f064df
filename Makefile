# make demo  - the milliAmpere crossing as a fleet of processes, recorded and replayed into Rerun
#              (runs/up/), then every case of the paper with Table I and Figs. 2-4 (runs/paper/)
# make test  - lint (ruff) and the test suite
# make bench - allocation QP against CVXPY, and the simulator's real-time factor
# make bench-scale - 4 to 32 vessels as processes at 1x (about 6 minutes)
# make fuzz  - 10 000 malformed inputs (hypothesis) + 2 000 random ones at every entry point of a running fleet
# make bench-recording - recorder throughput (32 vessels at 1x), replay speed (10 min, 16 vessels)
# Each target creates or reuses .venv and installs the project into it from pyproject.toml.

PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-dev
BENCH_STAMP := $(VENV)/.installed-bench

.PHONY: demo test lint fuzz bench bench-scale bench-recording clean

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
	$(BIN)/fleet replay runs/up/run.mcap --save runs/up/run.rrd
	$(BIN)/fleet paper --out runs/paper
	@echo
	@echo "The fleet run is recorded in runs/up/run.mcap (every message) and runs/up/run.rrd (Rerun). Open it with"
	@echo "  $(BIN)/rerun runs/up/run.rrd                          native viewer (needs a display)"
	@echo "  $(BIN)/fleet replay runs/up/run.mcap --web            web viewer: open http://127.0.0.1:9090"

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

test: lint
	$(BIN)/python -m pytest

fuzz: $(STAMP)
	$(BIN)/python -m pytest -m fuzz -s tests/test_fuzz.py

bench: $(BENCH_STAMP)
	$(BIN)/fleet bench allocation
	$(BIN)/fleet bench sim

bench-scale: $(STAMP)
	$(BIN)/fleet bench scale

bench-recording: $(STAMP)
	$(BIN)/fleet bench recording

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
