# Two commands for a fresh machine:
#   make train   set up .venv/ (created or reused) and train PETS on cart-pole
#   make test    set up .venv/ the same way and run the test suite
#
# TORCH_VERSION pins the torch build to install (this project's machines have
# a CPU build of 2.13.0 on disk); pyproject.toml itself accepts any torch>=2.4.

PYTHON ?= python3
TORCH_VERSION ?= 2.13.0
VENV := .venv
# The stamp names the torch version, so another TORCH_VERSION reinstalls into the venv.
STAMP := $(VENV)/.installed-torch-$(TORCH_VERSION)
PYTEST_ARGS ?=

.PHONY: setup train test clean

$(STAMP): pyproject.toml
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --upgrade pip
	$(VENV)/bin/python -m pip install --quiet "torch==$(TORCH_VERSION)"
	$(VENV)/bin/python -m pip install --quiet -e ".[test,mujoco,video]"
	touch $(STAMP)

setup: $(STAMP)

train: $(STAMP)
	$(VENV)/bin/mbexplore train cartpole --agent pets --seed 0

test: $(STAMP)
	$(VENV)/bin/python -m pytest $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) runs .pytest_cache
