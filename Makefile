# Two commands on a fresh machine: `make serve` and `make test`.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
HOST ?= 127.0.0.1
PORT ?= 8080

.PHONY: install serve test lint bench eval clean

$(BIN)/activeface: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	@touch $@

install: $(BIN)/activeface

serve: install
	$(BIN)/python -m service --host $(HOST) --port $(PORT)

test: install
	$(BIN)/python -m pytest -q

lint: install
	$(BIN)/ruff check common service gallery clients evaluation tests bench
	$(BIN)/ruff format --check common service gallery clients evaluation tests bench
	$(BIN)/mypy

# Speed and quality tables (print markdown); each script's docstring says what it measures.
bench: install
	$(BIN)/python bench/pipeline.py
	$(BIN)/python bench/pose.py
	$(BIN)/python bench/detector.py
	$(BIN)/python bench/synthesis.py
	$(BIN)/python bench/synthesis_identity.py

# Every policy × protocol on $$ACTIVEFACE_DATASETS/pointing04 (default ../shared/datasets); report in out/eval.
eval: install
	$(BIN)/activeface eval

clean:
	rm -rf $(VENV) .pytest_cache .activeface
