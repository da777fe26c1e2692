# Two commands for a fresh machine with only Python 3.10+: `make demo` and `make test`.
# Both create .venv when it is missing and install the project into it first.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.seqil-installed
# constraints.txt pins the CPU torch build these machines hold on local disk; the package's
# own dependency on torch stays a range.
PIP    := $(BIN)/pip install --constraint constraints.txt

.PHONY: install demo test test-all lint bench clean

install: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(PIP) --quiet torch
	$(PIP) --quiet -e ".[dev]"
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/seqil demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

test-all: $(STAMP)
	$(BIN)/python -m pytest -q -m ""

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

bench: $(STAMP)
	$(BIN)/python benchmarks/oracles.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis
