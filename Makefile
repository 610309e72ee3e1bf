# qgdp-jax: every target creates and uses a local virtual environment (.venv) on first use.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
PY     := $(BIN)/python

# make train defaults: a reduced CPU profile on a dataset the project generates itself.
TASK    ?= hopper-medium-replay
VARIANT ?= q
ALGO    ?= qgdp
SEEDS   ?= 1
PROFILE ?= cpu
ARGS    ?=

.PHONY: install test test-long train bench toy grid-eval datasets clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	touch $@

install: $(VENV)/.installed

# make test: the everyday suite; make test-long: the pipeline-sized tests (float64 Gymnasium
# parity, end to end, kill -9 resume, ...). CI runs both; together they are the whole suite.
test: install
	$(PY) -m pytest -q -m "not long"

test-long: install
	$(PY) -m pytest -q -m long

train: install
	$(PY) -m experiments.train --task $(TASK) --algo $(ALGO) --variant $(VARIANT) --seeds $(SEEDS) --profile $(PROFILE) $(ARGS)

bench: install
	$(PY) -m experiments.bench $(ARGS)

toy: install
	$(PY) -m experiments.toy --out runs/toy $(ARGS)

grid-eval: install
	$(PY) -m experiments.grid_eval $(ARGS)

datasets: install
	$(PY) -m experiments.datasets build $(TASK) $(ARGS)

clean:
	rm -rf $(VENV) .pytest_cache
