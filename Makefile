# midle: `make run` runs the default study (data/examples/study.toml) on the embedded store (data/store); `make test` runs the tests.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# the tests read ROS 1/2 bags and MCAP files, run the Dask backend and serve sessions live (WebSocket, ROS 2 over Zenoh), so they install those extras too
EXTRAS := dev,hdf5,ros,mcap,dask,serve,ros2

.PHONY: setup run test test-slow bench claims paper readme-tables lint clean

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c constraints.txt -e '.[$(EXTRAS)]'
	@# compile the DARE kernels once into numba's disk cache, so the first solve of a test or a run does not
	$(BIN)/python -m midle_cli.lq.warmup
	@# offscreen rendering (midle render) needs libEGL or libOSMesa; install them only where that needs no prompt
	-@if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
		DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libosmesa6 >/dev/null 2>&1 \
		|| echo "make setup: could not install libegl1/libosmesa6 (midle render needs one of them)"; \
	fi
	touch $(STAMP)

run: setup
	$(BIN)/midle pipeline --config data/examples/study.toml

# the order is shuffled by pytest-randomly; the seed is printed at the end (replay: pytest --randomly-seed=N)
test: setup
	$(BIN)/pytest -q

# reruns every chain of claims/study.toml and checks the report's verdicts against claims/recorded/ (hours on 2 cores)
test-slow: setup
	$(BIN)/pytest -q -m slow

# writes benchmarks/results.json, then the README's speed table from it (so `make test` keeps agreeing with both)
bench: setup
	$(BIN)/python benchmarks/run.py
	$(BIN)/python claims/readme_tables.py

# runs the chains behind the README's reproduction tables and records their stats.json (hours on 2 cores)
claims: setup
	$(BIN)/python claims/record.py

# every experiment of the paper (data/examples/paper.toml) into one paper artifact, its claims table recorded into the README
paper: setup
	$(BIN)/python claims/paper.py

# writes the README's reproduction and speed tables from claims/recorded/ and benchmarks/results.json
readme-tables: setup
	$(BIN)/python claims/readme_tables.py

lint: setup
	$(BIN)/ruff check midle_cli tests benchmarks claims
	$(BIN)/mypy

clean:
	rm -rf $(VENV) data/store .pytest_cache
