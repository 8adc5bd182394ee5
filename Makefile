# midle: `make run` runs the default study on the embedded store (data/store); `make test` runs the tests.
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
	touch $(STAMP)

run: setup
	$(BIN)/midle simulate --task lunar-lander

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
