PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv demo test lint types unit bench clean

venv: $(STAMP)

# The venv holds mpe2 1.2.0 (simple_spread_v4); mpe2 1.1.1 (simple_spread_v3) goes into a folder
# of its own, $(VENV)/mpe2-1.1.1, for the tests that check v3 and v4 against each other.

$(STAMP): pyproject.toml constraints.txt
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -c constraints.txt -e '.[test,ray,minari,tensorboard,sports]'
	$(BIN)/pip install -q --no-deps --target $(VENV)/mpe2-1.1.1 mpe2==1.1.1
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/lga demo --out runs/demo

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks setup.py

types: $(STAMP)
	$(BIN)/mypy src

unit: $(STAMP)
	$(BIN)/pytest

test: lint types unit

bench: $(STAMP)
	$(BIN)/python benchmarks/env_throughput.py

clean:
	rm -rf $(VENV) runs
