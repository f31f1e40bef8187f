# Two commands do all the set-up on a fresh machine:
#   make demo   -> creates .venv, installs the project, runs `python -m eval.closed_loop --agents 200`
#   make test   -> creates .venv, installs the project + dev extra, runs the test suite
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: venv install demo test lint clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first, pinned: a CPU wheel of 2.13.0 lies on this machine's disk; any other pin pulls CUDA.
	$(BIN)/pip install -q torch==2.13.0

$(VENV)/.installed: $(BIN)/python pyproject.toml
	$(BIN)/pip install -q -e ".[dev]"
	touch $@

install: $(VENV)/.installed

demo: install
	$(BIN)/python -m eval.closed_loop --agents 200 --overwrite

test: install
	$(BIN)/python -m pytest -m "not slow" tests

lint: install
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV)
