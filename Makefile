# sam3d-vla. `make demo` and `make test` each set themselves up from nothing.
SHELL := /bin/bash
.DEFAULT_GOAL := help

VENV ?= .venv
PY := $(VENV)/bin/python
# A Python 3.12: $(PYTHON312) if given, else python3.12 on PATH if it runs, else pyenv's newest 3.12.
PYTHON312 ?= $(shell for c in python3.12 $$(ls -d $$HOME/.pyenv/versions/3.12*/bin/python3.12 2>/dev/null | sort -V -r) \
	$$(command -v pyenv >/dev/null && pyenv prefix 3.12 2>/dev/null | sed 's|$$|/bin/python3.12|'); do \
	"$$c" -c 'import sys; assert sys.version_info[:2] == (3, 12)' >/dev/null 2>&1 && { echo "$$c"; break; }; done)
STAMP := $(VENV)/.sam3d-installed-$(shell cat pyproject.toml constraints.txt | sha256sum | cut -c1-16)
export HF_HUB_OFFLINE ?= 1
export TOKENIZERS_PARALLELISM ?= false
DEMO_DIR ?= demo_out
PYTEST_ARGS ?=
# pytest-xdist processes for `make test` (2: this project's reference machine has 2 cores; 0: in-process).
TEST_WORKERS ?= 2

.PHONY: help install install-calvin test test-all lint format bench bench-real demo reproduce-libero reproduce-calvin clean

help:  ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-18s %s\n", $$1, $$2}'

$(STAMP): pyproject.toml constraints.txt
	@test -n "$(PYTHON312)" || { echo "error: no Python 3.12 found (PATH or pyenv). Install one, or pass PYTHON312=/path/to/python3.12" >&2; exit 1; }
	@test -x $(PY) || { echo "creating $(VENV) with $(PYTHON312)"; "$(PYTHON312)" -m venv $(VENV); }
	@echo "installing the pinned dependency set into $(VENV) (a few minutes the first time; pip's output: $(VENV)/install.log)"
	@{ $(PY) -m pip install -q --upgrade pip \
	  && $(PY) -m pip install -q -c constraints.txt setuptools wheel \
	  && $(PY) -m pip install -q -c constraints.txt -e '.[dev,libero]'; } > $(VENV)/install.log 2>&1 \
	  || { tail -n 40 $(VENV)/install.log >&2; echo "error: the install failed; pip's whole output: $(VENV)/install.log" >&2; exit 1; }
	@rm -f $(VENV)/.sam3d-installed-*; touch $@

install: $(STAMP)  ## make the venv (Python 3.12) and install the package editable with the dev and libero extras

# CALVIN's sources: a folder with calvin_env/ and calvin/calvin_models/ (default ../shared/vendor when it exists,
# else their repositories at the pinned commits; docs/calvin.md).
CALVIN_SRC ?=
install-calvin: install  ## CALVIN's simulator and eval package into the venv (pybullet compiles once, ~11 min)
	@VENV=$(VENV) CALVIN_SRC=$(CALVIN_SRC) bash reproduce/install_calvin.sh

test: install  ## run the test suite (slow/gpu tiers skipped with a reason), on TEST_WORKERS processes
	$(PY) -m pytest -q -n $(TEST_WORKERS) $(PYTEST_ARGS)

test-all: install  ## also run the slow tier (long CPU runs)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --run-slow $(PYTEST_ARGS)

lint: install  ## ruff check + format check
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

format: install  ## ruff autofix + format
	$(PY) -m ruff check --fix .
	$(PY) -m ruff format .

bench: install  ## run every benchmark in benchmarks/ but the real-size one (prints BENCH lines)
	@set -e; for b in $(filter-out benchmarks/real_size.py,$(wildcard benchmarks/*.py)); do echo "== $$b"; $(PY) $$b; done

bench-real: install  ## real-size models through the real code paths (benchmarks/real_size.py; a GPU, or hours on a CPU)
	$(PY) benchmarks/real_size.py

demo: install  ## annotate and train on the bundled sample with tiny models (a few minutes on a CPU)
	$(PY) -m sam3d.demo --out $(DEMO_DIR)

reproduce-libero: install  ## the paper's LIBERO chain annotate -> train -> eval -> table (SMOKE=1: tiny, CPU, offline)
	SMOKE=$(SMOKE) PY=$(PY) bash reproduce/libero.sh

reproduce-calvin: install  ## the paper's CALVIN ABC->D chain (SMOKE=1: env D rollouts, tiny, CPU, offline)
	SMOKE=$(SMOKE) PY=$(PY) bash reproduce/calvin.sh

clean:  ## remove build outputs (not the venv)
	rm -rf $(DEMO_DIR) .pytest_cache build *.egg-info
