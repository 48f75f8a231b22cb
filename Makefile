# Two entry points for a fresh machine (see README.md):
#   make demo   set up .venv, build the tutorial dataset, run the tutorial pipeline
#   make test   set up .venv, build the tutorial dataset (the shipped model's data) if needed,
#               run ruff, the unit tests, every notebook (twice) and the learner-notebook
#               check, in fast mode
#   make lab    the same .venv with the lab extras, the tutorial dataset, then JupyterLab
#               at the first notebook
#   make test-lab  JupyterLab in a real Chromium: every notebook, Run All Cells, checked
#               (NOTEBOOKS="00 03" for some; needs a Chromium, see README); fast mode
# and one for maintainers:
#   make model      train the tutorial config and write the shipped model
#   make baselines  the same for the two pose-only models of Table 1 (Pose, Pose+dPose)
#   make evaluate   every shipped model beside Template and Hold, both metrics of Table 1, the
#                   rollouts on all cores: benchmarks/results/evaluate.md (Table 1 (a), copied
#                   into README.md and benchmarks/RESULTS.md), evaluate_volume.md (b),
#                   evaluate_dynamics.md, evaluate_stages.md (where the time goes), evaluate.png
# model and baselines are safe to repeat: a finished run says so and is kept, an interrupted
# one resumes, and an export already made from the same checkpoint is kept; RESTART=1 trains
# from scratch (and so exports again), e.g. make model RESTART=1.
# TORCH picks the PyTorch wheel, e.g. make test TORCH=torch==2.13.0
PYTHON ?= python3
VENV ?= .venv
TORCH ?= torch>=2.2
RESTART ?=
NOTEBOOKS ?=
BIN := $(VENV)/bin
TRAIN_FLAGS := $(if $(filter 1 yes true,$(RESTART)),--restart)

.PHONY: setup data demo test test-lab model baselines evaluate lab

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --upgrade --quiet pip
	$(BIN)/python -m pip install --quiet "$(TORCH)"
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $@

data: setup
	$(BIN)/python -m data_synth build --preset tutorial --if-needed
	$(BIN)/python -m minimal_autoavatar heights --preset tutorial

demo: setup
	$(BIN)/python -m minimal_autoavatar demo

test: data
	$(BIN)/python -m ruff check .
	$(BIN)/python -m ruff format --check .
	AUTOAVATAR_FAST=1 $(BIN)/python -m pytest tests

model: data
	$(BIN)/python -m minimal_autoavatar train --config tutorial $(TRAIN_FLAGS)
	$(BIN)/python -m minimal_autoavatar export-model runs/tutorial/checkpoint.pt

baselines: data
	for c in tutorial_pose tutorial_pose_dpose; do \
		$(BIN)/python -m minimal_autoavatar train --config $$c $(TRAIN_FLAGS) && \
		$(BIN)/python -m minimal_autoavatar export-model runs/$$c/checkpoint.pt || exit 1; \
	done

evaluate: data
	$(BIN)/python benchmarks/evaluate.py
	$(BIN)/python benchmarks/results.py

test-lab: data
	$(BIN)/python -m pip install --quiet -e ".[dev,lab,browser]"
	AUTOAVATAR_FAST=1 AUTOAVATAR_LAB_NOTEBOOKS="$(NOTEBOOKS)" $(BIN)/python -m pytest -m browser -s \
		tests/test_lab_browser.py

lab: data
	$(BIN)/python -m pip install --quiet -e ".[dev,lab]"
	$(BIN)/python -m jupyter lab notebooks/00_the_jiggling_body_dataset.ipynb
