# midle: `make run` runs the default study (data/examples/study.toml) on the embedded store (data/store); `make test` runs the tests.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
EXTRAS := dev,hdf5

.PHONY: setup run test test-slow bench lint clean

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c constraints.txt -e '.[$(EXTRAS)]'
	@# offscreen rendering (midle render) needs libEGL or libOSMesa; install them only where that needs no prompt
	-@if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
		DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libosmesa6 >/dev/null 2>&1 \
		|| echo "make setup: could not install libegl1/libosmesa6 (midle render needs one of them)"; \
	fi
	touch $(STAMP)

run: setup
	$(BIN)/midle pipeline --config data/examples/study.toml

test: setup
	$(BIN)/pytest -q

test-slow: setup
	$(BIN)/pytest -q -m slow

bench: setup
	$(BIN)/python benchmarks/run.py

lint: setup
	$(BIN)/ruff check midle_cli tests benchmarks
	$(BIN)/mypy

clean:
	rm -rf $(VENV) data/store .pytest_cache
