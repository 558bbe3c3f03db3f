# The two entry points: `make demo` and `make test`. Both create .venv on a fresh machine.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
DEMO ?= demo

.PHONY: demo test lint format clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $@

demo: $(BIN)/.installed
	$(BIN)/jaxslam simulate --scenario one_loop --seed 0 --out $(DEMO)/log
	$(BIN)/jaxslam run $(DEMO)/log --out $(DEMO)/out
	@echo "figure: $(DEMO)/out/one_loop_seed0/figure.png  report: $(DEMO)/out/one_loop_seed0/report.json"

# The noise-fit tests compile large programs: a process of their own keeps XLA's compiler
# within memory (it aborted once sharing a process with the whole suite).
test: $(BIN)/.installed lint
	$(BIN)/python -m pytest -q --ignore=tests/test_tuning_cli.py
	$(BIN)/python -m pytest -q tests/test_tuning_cli.py

lint: $(BIN)/.installed
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(BIN)/.installed
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

clean:
	rm -rf $(VENV) $(DEMO) .pytest_cache .ruff_cache
