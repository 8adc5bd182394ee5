# midle: `make run` runs the default study (data/examples/study.toml) on the embedded store (data/store); `make test` runs the tests.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# the tests read ROS 1/2 bags and MCAP files, run the Dask backend and serve sessions live (WebSocket, ROS 2 over Zenoh), so they install those extras too
EXTRAS := dev,hdf5,ros,mcap,dask,serve,ros2

.PHONY: setup run test test-slow bench claims paper readme-tables lint clean lerobot-env

# set-up prints what it does and keeps the installer's output in $(SETUP_LOG); a failed step shows its tail
SETUP_LOG := $(VENV)/setup.log

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	@echo "make setup: a virtualenv in $(VENV) with midle and its extras ($(EXTRAS)); log: $(SETUP_LOG)"
	@$(PYTHON) -m venv $(VENV) && mkdir -p $(VENV) && : > $(SETUP_LOG)
	@echo "make setup: [1/3] pip (installs from the local indexes, a minute or two)"
	@$(BIN)/pip install --quiet --upgrade pip >>$(SETUP_LOG) 2>&1 && $(BIN)/pip install -c constraints.txt -e '.[$(EXTRAS)]' >>$(SETUP_LOG) 2>&1 \
		|| { tail -n 20 $(SETUP_LOG); echo "make setup: pip failed; the whole log is $(SETUP_LOG)"; exit 1; }
	@# compile the DARE kernels once into numba's disk cache, so the first solve of a test or a run does not
	@echo "make setup: [2/3] numba compiles the DARE and likelihood kernels into its cache (python -m midle_cli.lq.warmup)"
	@$(BIN)/python -m midle_cli.lq.warmup --verbose 2>>$(SETUP_LOG) || { tail -n 20 $(SETUP_LOG); exit 1; }
	@echo "make setup: [3/3] offscreen rendering libraries (libEGL / OSMesa) where apt-get needs no prompt"
	@# offscreen rendering (midle render) needs libEGL or libOSMesa; install them only where that needs no prompt
	-@if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
		DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libosmesa6 >/dev/null 2>&1 \
		|| echo "make setup: could not install libegl1/libosmesa6 (midle render needs one of them)"; \
	fi
	@touch $(STAMP)
	@echo "make setup: done ($(VENV) is ready; make run / make test)"

run: setup
	$(BIN)/midle pipeline --config data/examples/study.toml

# two workers (pytest-xdist) on the two cores; the order is shuffled by pytest-randomly, its seed printed at the end
# (replay: pytest -n 2 --randomly-seed=N)
test: setup
	$(BIN)/pytest -q -n 2

# reruns every chain of claims/study.toml and checks the report's verdicts against claims/recorded/ (hours on 2 cores)
# LeRobot's loader lives in an environment of its own (lerobot-env, below), built once like .venv, for its round-trip test
test-slow: setup lerobot-env
	$(BIN)/pytest -q -m slow

# writes benchmarks/results.json, then the generated tables from it (docs/performance.md; so `make test` keeps agreeing with both)
bench: setup
	$(BIN)/python benchmarks/run.py
	$(BIN)/python claims/readme_tables.py

# runs the chains behind docs/reproduction.md's tables and records their stats.json (hours on 2 cores)
claims: setup
	$(BIN)/python claims/record.py

# every experiment of the paper (data/examples/paper.toml) into one paper artifact, its claims table recorded into the docs
paper: setup
	$(BIN)/python claims/paper.py

# writes the generated tables of README.md and docs/ from claims/recorded/, benchmarks/results.json and the settings classes
readme-tables: setup
	$(BIN)/python claims/readme_tables.py

lint: setup
	$(BIN)/ruff check midle_cli tests benchmarks claims
	$(BIN)/mypy

clean:
	rm -rf $(VENV) $(LEROBOT_VENV) data/store .pytest_cache

# LeRobot's own loader, to check that every demos artifact midle writes loads with it (tests/test_lerobot_roundtrip.py builds
# this on demand). lerobot 0.4.4 declares torch < 2.11 and this project pins 2.13.0, so the environment sees the project's
# packages through a .pth file (torch is never replaced), gets lerobot with --no-deps and what LeRobotDataset imports,
# at the versions of constraints-lerobot.txt. BASE_PY: the interpreter whose packages it sees.
LEROBOT_VENV := .venv-lerobot
BASE_PY ?= $(BIN)/python

lerobot-env: $(LEROBOT_VENV)/.installed

$(LEROBOT_VENV)/.installed: constraints-lerobot.txt
	@echo "make lerobot-env: lerobot 0.4.4 in $(LEROBOT_VENV), on the torch of $(BASE_PY)"
	$(BASE_PY) -m venv --clear $(LEROBOT_VENV)
	$(BASE_PY) -c "import sysconfig; print(sysconfig.get_paths()['purelib'])" > \
		"$$($(LEROBOT_VENV)/bin/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")/_midle_base.pth"
	$(LEROBOT_VENV)/bin/pip install --quiet --no-deps -c constraints-lerobot.txt lerobot
	$(LEROBOT_VENV)/bin/pip install --quiet -c constraints-lerobot.txt datasets huggingface-hub accelerate av jsonlines
	touch $@
