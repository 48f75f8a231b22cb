# Two entry points for a fresh machine (see README.md):
#   make demo   set up .venv (PyTorch and the package), build the sequences of the tutorial
#               dataset it shows, roll the shipped model out beside the truth
#   make test   set up .venv, build the tutorial dataset (the shipped model's data) if needed,
#               run ruff, the unit tests, every notebook (twice) and the learner-notebook
#               check, in fast mode
#   make lab    the same .venv with the lab extras, the tutorial dataset, then JupyterLab
#               at the first notebook
#   make test-lab  JupyterLab in a real Chromium: every notebook, Run All Cells, checked
#               (NOTEBOOKS="00 03" for some; needs a Chromium, see README); fast mode
# and one for maintainers:
#   make model      train the tutorial config and write the shipped model
#   make baselines  the same for the baselines of Table 1 (SNARF, SoftSMPL, Pose, Pose+dPose,
#                   PoseTCN, G-embed, L-embed and the full model with the paper's inputs)
#   make table1     the experiment: trains and exports every shipped model that is missing
#                   (JOBS=2 at a time, one thread each; each export evaluates its model into
#                   the evaluation's cache, CACHE), then `make evaluate`, which reads those
#                   records and evaluates what no export did (Template, Hold): a re-run after
#                   adding a model costs that model's training and rollouts only
#   make evaluate   every shipped model beside Template and Hold, both metrics of Table 1, the
#                   rollouts on all cores: benchmarks/results/evaluate.md (Table 1 (a), copied
#                   into README.md and benchmarks/RESULTS.md), evaluate_volume.md (b),
#                   evaluate_dynamics.md, evaluate_stages.md (where the time goes), evaluate.png
# model and baselines are safe to repeat: a finished run says so and is kept, an interrupted
# one resumes, and an export already made from the same checkpoint is kept; RESTART=1 trains
# from scratch (and so exports again), e.g. make model RESTART=1.
# TORCH picks the PyTorch wheel, e.g. make test TORCH=torch==2.13.0
# Quiet by default (progress and results, not pip's or make's own lines); VERBOSE=1 shows all.
PYTHON ?= python3
VENV ?= .venv
TORCH ?= torch>=2.2
RESTART ?=
JOBS ?= 2
TEST_JOBS ?= auto
TEST_KERNELS ?= $(if $(shell grep -qs avx512f /proc/cpuinfo && echo yes),avx2)
# every shipped model (pretrained.SHIPPED_NAMES), the longest to train and export first (the
# minutes of benchmarks/results/table1_run.md), so that JOBS=2 at a time finish together
SHIPPED := tutorial_snarf tutorial tutorial_posetcn tutorial_gembed tutorial_lembed \
	tutorial_pose_dpose tutorial_pose tutorial_paper_inputs tutorial_softsmpl
MODELS := minimal_autoavatar/models
# the experiment's evaluation cache: an export evaluates its model into it, make evaluate
# reads those records instead of evaluating the model again
CACHE ?= outputs/table1/cache
NOTEBOOKS ?=
BIN := $(VENV)/bin
TRAIN_FLAGS := $(if $(filter 1 yes true,$(RESTART)),--restart)
VERBOSE ?=
LOUD := $(filter 1 yes true,$(VERBOSE))
Q := $(if $(LOUD),,@)
# --no-compile: Python compiles the modules it imports when it first imports them, rather than
# pip compiling every file of PyTorch at install
PIP := $(BIN)/python -m pip install --no-compile $(if $(LOUD),,--quiet --quiet)

.PHONY: setup setup-dev data demo test test-lab model baselines table1 evaluate lab

# the package and PyTorch (what the demo needs), then the test tools
setup: $(VENV)/.installed
setup-dev: $(VENV)/.installed-dev

$(VENV)/.installed: pyproject.toml
	@echo "setup: $(VENV), PyTorch ($(TORCH)) and the package (about a minute the first time)"
	$(Q)$(PYTHON) -m venv $(VENV)
	$(Q)$(PIP) "$(TORCH)"
	$(Q)$(PIP) -e .
	$(Q)touch $@

$(VENV)/.installed-dev: $(VENV)/.installed
	@echo "setup: the test tools (the package's dev extras: pytest, pytest-xdist, nbclient, ipykernel, ruff)"
	$(Q)$(PIP) -e ".[dev]"
	$(Q)touch $@

data: setup
	$(Q)$(BIN)/python -m data_synth build --preset tutorial --if-needed
	$(Q)$(BIN)/python -m minimal_autoavatar heights --preset tutorial

demo: setup
	$(Q)$(BIN)/python -m minimal_autoavatar demo

# the tests in TEST_JOBS processes (pytest-xdist; default: the cores, at most 4), one thread
# each, every process starting on a slow test (conftest.py); the tiny dataset the unit tests
# share is built before them, not by two at once. On a CPU with AVX-512 they run PyTorch's
# AVX2 kernels (TEST_KERNELS, PyTorch's ATEN_CPU_CAPABILITY; empty: PyTorch's own choice):
# the AVX-512 log1p of PyPI's CUDA build, inside the decoder's Softplus, is several times
# slower (benchmarks/results/torch_builds.md)
test: data setup-dev
	$(Q)$(BIN)/python -m ruff check .
	$(Q)$(BIN)/python -m ruff format --check .
	$(Q)$(BIN)/python -m data_synth build --preset tiny --if-needed
	$(Q)$(BIN)/python -m minimal_autoavatar heights --preset tiny
	$(Q)AUTOAVATAR_FAST=1 OMP_NUM_THREADS=1 $(if $(TEST_KERNELS),ATEN_CPU_CAPABILITY=$(TEST_KERNELS)) \
		$(BIN)/python -m pytest -n $(TEST_JOBS) \
		--maxprocesses 4 --dist worksteal tests

model: data
	$(BIN)/python -m minimal_autoavatar train --config tutorial $(TRAIN_FLAGS)
	$(BIN)/python -m minimal_autoavatar export-model runs/tutorial/checkpoint.pt --cache $(CACHE)

baselines: data
	for c in $(filter-out tutorial,$(SHIPPED)); do \
		$(BIN)/python -m minimal_autoavatar train --config $$c $(TRAIN_FLAGS) && \
		$(BIN)/python -m minimal_autoavatar export-model runs/$$c/checkpoint.pt --cache $(CACHE) \
		|| exit 1; \
	done

# a missing shipped model: its training (resumed if interrupted) and export (its rows of
# Table 1, into the cache), on one thread
$(MODELS)/%.pt:
	OMP_NUM_THREADS=1 $(BIN)/python -m minimal_autoavatar train --config $* --quiet
	OMP_NUM_THREADS=1 $(BIN)/python -m minimal_autoavatar export-model runs/$*/checkpoint.pt \
		--cache $(CACHE)

table1: data
	$(MAKE) --no-print-directory -j$(JOBS) $(SHIPPED:%=$(MODELS)/%.pt)
	$(MAKE) --no-print-directory evaluate

evaluate: data
	$(BIN)/python benchmarks/evaluate.py --cache $(CACHE)
	$(BIN)/python benchmarks/results.py

test-lab: data setup-dev
	$(Q)$(PIP) -e ".[dev,lab,browser]"
	AUTOAVATAR_FAST=1 AUTOAVATAR_LAB_NOTEBOOKS="$(NOTEBOOKS)" $(BIN)/python -m pytest -m browser -s \
		tests/test_lab_browser.py

lab: data setup-dev
	@echo "setup: the lab extras (JupyterLab, ipywidgets, anywidget, trame)"
	$(Q)$(PIP) -e ".[dev,lab]"
	$(BIN)/python -m jupyter lab notebooks/00_the_jiggling_body_dataset.ipynb
