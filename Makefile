# Two commands set everything up: `make demo` and `make test`.
# Each creates .venv when missing and installs the pinned dependencies
# (requirements.lock constrains every transitive version).
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test lint format bench clean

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
	$(BIN)/ruff format --check src tests benchmarks
	$(BIN)/python -m pytest -n 2 --dist loadgroup -q

# the style is ruff's: `make format` lays the code out, `make lint` checks it and the rules
lint: $(VENV)/.test-installed
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks

format: $(VENV)/.test-installed
	$(BIN)/ruff check --fix src tests benchmarks
	$(BIN)/ruff format src tests benchmarks

# every benchmark the docs cite, with the arguments whose output they quote (hours on 2 cores;
# some print their figures, others also write their page under docs/: docs/benchmarks.md)
bench: $(VENV)/.test-installed
	$(BIN)/python benchmarks/read_logs.py
	$(BIN)/python benchmarks/path_fitness.py
	$(BIN)/python benchmarks/lines.py
	$(BIN)/python benchmarks/representable_optimum.py
	$(BIN)/python benchmarks/fitness_vs_accuracy.py --seeds 20 --plot docs/results/ch5/fitness_vs_accuracy.png
	$(BIN)/python benchmarks/real_logs.py --seeds 3 --faults
	$(BIN)/python benchmarks/stress.py --seeds 3
	$(BIN)/python benchmarks/battery.py --seeds 3 --write
	$(BIN)/python benchmarks/speed.py --repeat 1
	$(BIN)/python benchmarks/fuzz.py --cases 2000 --seed 1

clean:
	rm -rf $(VENV) results
