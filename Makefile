# Set-up is part of every target: the first run creates .venv and installs the project.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench clean-venv

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# the CPU build of torch first, pinned, so nothing pulls an unpinned (CUDA) torch
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test,miqp,ray,notebooks,torchrl,skrl]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m cmba_opt.demo

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -ra

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/python benchmarks/train_speed.py

clean-venv:
	rm -rf $(VENV)
