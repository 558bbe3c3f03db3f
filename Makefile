# The two entry points: `make demo` and `make test`. Both create .venv on a fresh machine.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
DEMO ?= demo

.PHONY: demo paper test test-suite test-mc-tuning test-fast lint format clean

# --no-compile: pip's byte-compiling every installed module (most of them never imported)
# took half of the install; Python compiles the ones a run imports, once, when it imports them.
$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --no-compile -e '.[dev]'
	touch $@

# The main job: the paper's figures and claims at a laptop size, in $(DEMO)/report.md.
demo: $(BIN)/.installed
	$(BIN)/python experiments/paper.py --size demo --out $(DEMO)
	@echo "report: $(DEMO)/report.md"

# The same at full size (100 missions per scenario, all five scenarios, nominal and realistic
# sensors): about 100 min on 2 cores with nothing else running.
paper: $(BIN)/.installed
	$(BIN)/python experiments/paper.py --size full

# The noise-fit and Monte-Carlo tests compile large programs: processes of their own keep
# XLA's compiler within memory (it aborted when they shared one with the whole suite). They
# run after the rest of the suite, one file a worker. The test processes and the jaxslam
# processes they start share a persistent compilation cache, one a lane
# (.pytest_cache/jax-compilation-cache*, see tests/conftest.py).
# Each pytest run has $(WORKERS) worker processes (pytest-xdist, one a core; each keeps XLA to
# one thread, tests/conftest.py), the tests of one file on one worker (--dist loadfile: a
# file's module fixtures and compiled programs are made once).
WORKERS ?= 2
# the Monte-Carlo and noise-fit lane's files
MC_LANE := tests/test_montecarlo.py tests/test_montecarlo_modes.py tests/test_tuning_cli.py \
	tests/test_fit_noise_search.py tests/test_joint_tuning.py
PYTEST := $(BIN)/python -m pytest -q -n $(WORKERS) --dist loadfile

test: $(BIN)/.installed lint
	@$(MAKE) --no-print-directory test-suite test-mc-tuning

test-suite: $(BIN)/.installed
	$(PYTEST) $(addprefix --ignore=,$(MC_LANE))

test-mc-tuning: export JAX_COMPILATION_CACHE_DIR = $(CURDIR)/.pytest_cache/jax-compilation-cache-mc
test-mc-tuning: $(BIN)/.installed
	$(PYTEST) $(MC_LANE)

# The inner loop for development (under 3 minutes): lint and the tests not marked slow
# (tests/conftest.py names the slow ones).
test-fast: $(BIN)/.installed lint
	$(PYTEST) -m "not slow" $(addprefix --ignore=,$(MC_LANE))

lint: $(BIN)/.installed
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(BIN)/.installed
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

clean:
	rm -rf $(VENV) $(DEMO) .pytest_cache .ruff_cache
