# Two commands set everything up: `make demo` and `make test`.
# Each creates .venv when missing and installs the pinned dependencies
# (requirements.lock constrains every transitive version).
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test lint bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(VENV)/.run-installed: pyproject.toml requirements.lock | $(BIN)/python
	$(BIN)/python -m pip install -q -c requirements.lock -e .
	touch $@

$(VENV)/.test-installed: pyproject.toml requirements.lock | $(BIN)/python
	$(BIN)/python -m pip install -q -c requirements.lock -e '.[test]'
	touch $@ $(VENV)/.run-installed

demo: $(VENV)/.run-installed
	$(BIN)/evoslam demo

test: $(VENV)/.test-installed
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/python -m pytest -n 2 --dist loadgroup -q

# the code is wrapped by hand at 100 columns (pyproject's line-length), not by `ruff format`,
# whose layout differs in 53 files: lint is the rule check that `make test` also runs
lint: $(VENV)/.test-installed
	$(BIN)/ruff check src tests benchmarks

bench: $(VENV)/.test-installed
	$(BIN)/python benchmarks/read_logs.py
	$(BIN)/python benchmarks/path_fitness.py
	$(BIN)/python benchmarks/lines.py
	$(BIN)/python benchmarks/speed.py

clean:
	rm -rf $(VENV) results
