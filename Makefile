# The two set-up commands of the README: `make demo` (the main job) and `make test`.
# Each creates the virtual environment if needed and (re)installs what it needs, pinned by
# constraints.txt, so a fresh machine needs nothing but Python 3.10+ and make.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
PIP    := $(BIN)/python -m pip --disable-pip-version-check
DEMO   ?= runs/demo

.PHONY: venv install install-test demo test lint bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

venv: $(BIN)/python

install: venv
	$(PIP) install -q -c constraints.txt -e .

install-test: venv
	$(PIP) install -q -c constraints.txt -e ".[test,bench]"

demo: install
	$(BIN)/microtraffic train gym id=CartPole-v1 num_envs=8 --workers 2 --frames 150000 \
		--seed 0 --out $(DEMO)
	$(BIN)/microtraffic evaluate $(DEMO)/checkpoint.pt --episodes 20

lint: install-test
	$(BIN)/ruff check src tests benchmarks

test: install-test lint
	$(BIN)/python -m pytest -q

bench: install-test
	$(BIN)/python benchmarks/a3c_cartpole.py

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
