# Two entry points for a fresh machine (see README.md):
#   make demo   set up .venv, build the tutorial dataset, run the tutorial pipeline
#   make test   set up .venv, build the tutorial dataset (the shipped model's data) if needed,
#               run ruff, the unit tests, every notebook (nbval) and the learner-notebook
#               check, in fast mode
# and one for maintainers:
#   make model  train the tutorial config and write the shipped model (about 10 minutes)
# TORCH picks the PyTorch wheel, e.g. make test TORCH=torch==2.13.0
PYTHON ?= python3
VENV ?= .venv
TORCH ?= torch>=2.2
BIN := $(VENV)/bin

.PHONY: setup data demo test model lab

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --upgrade --quiet pip
	$(BIN)/python -m pip install --quiet "$(TORCH)"
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $@

data: setup
	$(BIN)/python -m data_synth build --preset tutorial --if-needed

demo: setup
	$(BIN)/python -m minimal_autoavatar demo

test: data
	$(BIN)/python -m ruff check .
	$(BIN)/python -m ruff format --check .
	AUTOAVATAR_FAST=1 $(BIN)/python -m pytest --nbval-lax \
		--nbval-sanitize-with tests/nbval_sanitize.cfg --nbval-cell-timeout=600 \
		tests notebooks

model: data
	$(BIN)/python -m minimal_autoavatar train --config tutorial --restart
	$(BIN)/python -m minimal_autoavatar export-model runs/tutorial/checkpoint.pt

lab: setup
	$(BIN)/python -m pip install --quiet -e ".[dev,lab]"
	$(BIN)/python -m jupyter lab notebooks
