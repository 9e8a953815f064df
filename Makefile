# make demo  - the milliAmpere crossing as a fleet of processes, recorded and replayed into Rerun
#              (runs/up/), then every case of the paper with Table I and Figs. 2-4 (runs/paper/)
# make test  - lint (ruff) and the whole default test suite (what CI runs, 8 to 13 minutes on 2 cores)
# make test-restarts - an agent, then a hull, killed and started again under fleet up, both hulls, a hull frozen, a recorder and then the router killed (6 minutes)
# make test-long     - the full 400 s versions of the lockstep reproductions that make test ends after the arrivals (3 minutes)
# make test-cluster  - fleet evaluate on a Dask scheduler and two workers started as processes, a worker killed, --resume (3 minutes)
# make check - lint and the fast lane: every test that starts no process and runs no full scenario (< 2 min)
# make bench - allocation QP against CVXPY, the simulator's real-time factor and its speed against a worktree of an earlier commit (about 8 minutes)
# make bench-scale - 4 to 32 vessels as processes at 1x (about 6 minutes)
# make fuzz  - 10 000 malformed inputs (hypothesis) + 2 000 random ones at every entry point of a running fleet
# make bench-recording - recorder throughput (32 vessels at 1x), replay speed (10 min, 16 vessels)
# make lock  - renew the lock files (requirements/*.lock) from pyproject.toml's ranges
# Each target creates or reuses .venv and installs into it the exact tested set from the lock file
# (requirements/dev.lock), then the project itself from pyproject.toml.

PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-dev
BENCH_STAMP := $(VENV)/.installed-bench

.PHONY: demo test test-restarts test-cluster test-long check lint lock fuzz bench bench-scale bench-recording clean

$(STAMP): pyproject.toml requirements/dev.lock
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -r requirements/dev.lock
	$(BIN)/python -m pip install --quiet --no-deps -e .
	touch $(STAMP)

$(BENCH_STAMP): $(STAMP) requirements/bench.lock
	$(BIN)/python -m pip install --quiet -r requirements/bench.lock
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

# The default suite in two passes: first everything but the serial tests on both cores (unit
# tests, simulations, lockstep fleets: each worker keeps its own cache of full runs, and a lockstep
# fleet computes the same bits at any load), then the serial tests one at a time, because the
# realtime fleets among them measure deadlines and latencies that another test's load would change
# (tests/conftest.py). The opt-in lanes stay out of both, as pyproject.toml's addopts has it.
OPT_IN := browser or netns or fuzz or restarts or cluster or long

test: lint
	$(BIN)/python -m pytest -m 'not serial and not ($(OPT_IN))' -n 2 --dist worksteal
	$(BIN)/python -m pytest -m 'serial and not ($(OPT_IN))'

check: lint
	$(BIN)/python -m pytest -m 'not slow and not process'

lock: $(STAMP)
	$(BIN)/python -m pip install --quiet pip-tools
	$(BIN)/pip-compile --quiet --extra dev --strip-extras --no-emit-index-url --no-emit-find-links \
		--output-file requirements/dev.lock pyproject.toml
	$(BIN)/pip-compile --quiet --extra dev --extra bench --strip-extras --no-emit-index-url --no-emit-find-links \
		--constraint requirements/dev.lock --output-file requirements/bench.lock pyproject.toml

fuzz: $(STAMP)
	$(BIN)/python -m pytest -m fuzz -s tests/test_fuzz.py

test-restarts: $(STAMP)
	$(BIN)/python -m pytest -m restarts tests/test_restarts.py

test-cluster: $(STAMP)
	$(BIN)/python -m pytest -m cluster tests/test_dask_studies.py

test-long: $(STAMP)
	$(BIN)/python -m pytest -m long

bench: $(BENCH_STAMP)
	$(BIN)/fleet bench allocation
	$(BIN)/fleet bench sim

bench-scale: $(STAMP)
	$(BIN)/fleet bench scale

bench-recording: $(STAMP)
	$(BIN)/fleet bench recording

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
