# `make leaderboard` (the main job) and `make test` each create the virtual environment on first use.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python

# torch is installed first, on its own: `pip install $(TORCH_SPEC)` from pip's configured index. On this
# project's machines that index serves the CPU build. On a stock Linux x86_64 machine the default wheel is
# the CUDA build (several GB); for the CPU build there, point pip at the PyTorch CPU index:
#   make test TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
TORCH_SPEC      ?= torch==2.13.0
TORCH_INDEX_URL ?=

.PHONY: leaderboard demo test test-all lint typecheck docs bench clean

# constraints.txt pins the numerical packages the committed results were computed with (CONSTRAINTS= lifts it)
CONSTRAINTS     ?= constraints.txt

$(VENV)/.installed: pyproject.toml $(CONSTRAINTS)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH_SPEC)" $(if $(TORCH_INDEX_URL),--index-url $(TORCH_INDEX_URL))
	$(PY) -m pip install -q -e ".[dev,rl,plot]" $(if $(CONSTRAINTS),-c $(CONSTRAINTS))
	touch $@

$(VENV)/.docs-installed: $(VENV)/.installed
	$(PY) -m pip install -q -e ".[docs]" $(if $(CONSTRAINTS),-c $(CONSTRAINTS))
	touch $@

leaderboard: $(VENV)/.installed
	$(PY) -m experiments.leaderboard

demo: $(VENV)/.installed
	$(PY) -m experiments.demo

# the fast tier on every core (pytest-xdist): everything but the end-to-end tests marked slow
test: $(VENV)/.installed
	$(PY) -m pytest -n auto -m "not slow"

# the whole suite, slow end-to-end tests included (what CI runs); plain `pytest` runs it in one process
test-all: $(VENV)/.installed
	$(PY) -m pytest -n auto

lint: $(VENV)/.installed
	$(PY) -m ruff check .

typecheck: $(VENV)/.installed
	$(PY) -m mypy

# the documentation site (docs/, mkdocs.yml) into site/; warnings are errors
docs: $(VENV)/.docs-installed
	$(PY) -m mkdocs build --strict

bench: $(VENV)/.installed
	$(PY) -m experiments.bench_detector

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache site
