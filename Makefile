# grainfall — the two commands of the README create their own environment.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint format clean env bench docs

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

env: $(STAMP)

demo: $(STAMP)
	rm -rf runs/demo
	$(BIN)/grainfall run --preset water --scale 0.12 --until 1.2 --set output.snapshot_interval=0.1 --out runs/demo
	$(BIN)/grainfall analyze runs/demo
	$(BIN)/grainfall figures runs/demo
	@echo "demo figures in runs/demo/figures"

# two pytest workers (pytest-xdist); tests sharing a module or session fixture run on one of them
test: $(STAMP)
	$(BIN)/ruff check src tests benchmarks examples
	$(BIN)/ruff format --check src tests benchmarks examples
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict  # not --quiet: it hides the warnings from --strict

format: $(STAMP)
	$(BIN)/ruff format src tests benchmarks examples
	$(BIN)/ruff check --fix src tests benchmarks examples

# the documentation site (mkdocs.yml) into site/; `make test` builds it with warnings as errors
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build
	@echo "site in site/index.html"

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_grains.py

clean:
	rm -rf runs build dist .pytest_cache site
