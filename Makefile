# The two set-up commands of the README: `make demo` (the main job) and `make test`.
# Each creates the virtual environment if needed and (re)installs what it needs, pinned by
# constraints.txt, so a fresh machine needs nothing but Python 3.10+ and make.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
PIP    := $(BIN)/python -m pip --disable-pip-version-check
DEMO   ?= runs/demo
DEMO_SECONDS ?= 240
PRETRAIN_SECONDS ?= 1800
# the shipped model's seed (docs/pretrained.md's ladder has the seed-1 run of the same recipe)
PRETRAIN_SEED ?= 0
# The main job's recipe (and the pretrained model's) is data: src/microtraffic/recipes/
# roundabout.toml, read by `microtraffic train --recipe roundabout`, the benchmark and the tests.

.PHONY: venv install install-test demo pretrained test lint bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

venv: $(BIN)/python

install: venv
	$(PIP) install -q -c constraints.txt -e .

install-test: venv
	$(PIP) install -q -c constraints.txt -e ".[test,bench,ray]"
	$(PIP) install -q -c constraints.txt --no-deps -e plugins/microtraffic-heavy-vehicles
	$(PIP) install -q -c constraints.txt -e plugins/microtraffic-sumo

# The main job: roundabout drivers with driving styles (features mode, 2 workers, a few
# minutes), then a style sweep against the IDM baseline, written to $(DEMO)/report.
demo: install
	$(BIN)/microtraffic train --recipe roundabout --seconds $(DEMO_SECONDS) --out $(DEMO)
	$(BIN)/microtraffic evaluate $(DEMO)/checkpoint.pt --steps 600 --num-envs 16 --env draw=False \
		--sweep aggressiveness=0,0.25,0.5,0.75,1 --sweep target_speed=4.5,5.5,6.5,7.5,8.5

# The pretrained model shipped as package data (src/microtraffic/pretrained/).
pretrained: install
	$(BIN)/microtraffic train --recipe roundabout --seconds $(PRETRAIN_SECONDS) --seed $(PRETRAIN_SEED) \
		--out runs/pretrained
	$(BIN)/python -c "from microtraffic.a3c.checkpoint import export_policy; \
		export_policy('runs/pretrained/checkpoint.pt', \
		'src/microtraffic/pretrained/roundabout_features.pt')"

lint: install-test
	$(BIN)/ruff check src tests benchmarks plugins tutorials

test: install-test lint
	$(BIN)/python -m pytest -q tests plugins/microtraffic-heavy-vehicles/tests \
		plugins/microtraffic-sumo/tests

bench: install-test
	$(BIN)/python benchmarks/a3c_cartpole.py

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
