# `make test` and `make train` work on a fresh machine: they create .venv when it is missing.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# CPU build of torch: fast to install, and what CI runs. GPU users: see README "Installing for a GPU".
TORCH_REQUIREMENT ?= torch==2.13.0
CONFIG ?= configs/default.yaml
OUT ?= runs/default

.PHONY: install test lint train bench docs clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q "$(TORCH_REQUIREMENT)"
	$(BIN)/python -m pip install -q -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

# the [docs] extra (mkdocs-material, mkdocstrings) is not in dev: only the docs build needs it
DOCS_STAMP := $(VENV)/.docs-installed
$(DOCS_STAMP): $(STAMP) pyproject.toml
	$(BIN)/python -m pip install -q -e ".[docs]"
	touch $(DOCS_STAMP)

lint: $(STAMP)
	$(BIN)/ruff check sdeoc_torch tests $(wildcard benchmarks examples train.py)
	$(BIN)/mypy

test: lint  # ruff, mypy, then the tests
	$(BIN)/python -m pytest -q

train: $(STAMP)
	$(BIN)/python train.py --config $(CONFIG) --out $(OUT)

docs: $(DOCS_STAMP)  # the site (docs/, the API reference from the docstrings) into build/site; a warning fails
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache build/site
