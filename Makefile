# DGP stack — developer commands. `make test` is what CI runs (.ci/run).
PYTHON ?= python3.11
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(VENV)/bin/pip
STAMP  := $(VENV)/.installed

.PHONY: help install lint format protos check-protos test test-fast eval bench clean

help:  ## list targets
	@grep -E '^[a-z-]+:.*##' $(MAKEFILE_LIST) | sed 's/:.*##/\t/'

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q -e '.[dev]'
	@touch $(STAMP)

install: $(STAMP)  ## create .venv and install the project with dev tools

lint: $(STAMP)  ## ruff lint + format check
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP)  ## apply ruff fixes and formatting
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

protos: $(STAMP)  ## regenerate protos/dgp/v1/*_pb2.py from the .proto sources
	$(PY) -m protos.generate

check-protos: $(STAMP)  ## fail if the committed generated code differs from a fresh generation
	$(PY) -m protos.generate --check

test: $(STAMP) lint check-protos  ## lint + the whole test suite (what CI runs)
	$(PY) -m pytest -q

test-fast: $(STAMP)  ## the suite without slow end-to-end tests
	$(PY) -m pytest -q -m "not slow"

EVAL_AGENT ?= dgp
eval: $(STAMP)  ## one seed per route of every suite with the shipped models (EVAL_AGENT=dgp|cil|route-mpc|expert)
	$(VENV)/bin/dgp eval --suite carnovel-lite --agent $(EVAL_AGENT) --seeds 1 --out results/eval-$(EVAL_AGENT)

bench: $(STAMP)  ## planner benchmark against mpc.pytorch (quick)
	$(VENV)/bin/dgp bench mpc --quick --json results/bench-mpc.json

clean:
	rm -rf $(VENV) results .pytest_cache .ruff_cache
