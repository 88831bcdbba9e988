# The targets bootstrap .venv on first use and re-install only when pyproject.toml changes.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO_STAMP := $(VENV)/.installed-demo
# The solver baselines (TinyMPC, DAQP) live in their own venv: tinympc pins scipy<1.12 (numpy 1.26), which must
# never reach .venv. `make bench` builds it (tinympc compiles from source, ~2 min); `make test` never needs it.
BENCH_VENV := .venv-bench
BENCH_STAMP := $(BENCH_VENV)/.installed
BENCH_PACKAGES := tinympc==0.0.8 daqp==0.11.0

.PHONY: demo test lint bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# The test tools (pytest, hypothesis, mavsdk, ruff, dask) only with `make test`; the demo needs the package alone.
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP) $(DEMO_STAMP)

$(DEMO_STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e .
	touch $(DEMO_STAMP)

demo: $(DEMO_STAMP)
	$(BIN)/vtol-companion demo
	$(BIN)/vtol-companion demo --link-delay-ms 5

# The tests in two passes: those that do not depend on real time on all cores (pytest-xdist, one module per
# worker so that module fixtures are built once), then the `realtime` ones (flights whose assertions need the
# loop, the SITL or PX4 to keep real time) one at a time, alone on the machine: two flights at once on 2 cores
# missed ticks and failed. Both passes always run; the target fails if either did (exit 5, a pass that a
# PYTEST_ADDOPTS filter left empty, is no failure).
TEST_WORKERS ?= auto
test: $(STAMP)
	$(BIN)/ruff check .
	MPLBACKEND=Agg $(BIN)/python -m pytest -q -m "not realtime" -n $(TEST_WORKERS) --dist loadfile; a=$$?; \
	MPLBACKEND=Agg $(BIN)/python -m pytest -q -m realtime -n 0; b=$$?; \
	echo "make test: pytest exit codes $$a (not realtime, $(TEST_WORKERS) workers), $$b (realtime, one at a time)"; \
	{ [ $$a -eq 0 ] || [ $$a -eq 5 ]; } && { [ $$b -eq 0 ] || [ $$b -eq 5 ]; }

lint: $(STAMP)
	$(BIN)/ruff check .

$(BENCH_STAMP): Makefile
	test -x $(BENCH_VENV)/bin/python || $(PYTHON) -m venv $(BENCH_VENV)
	$(BENCH_VENV)/bin/python -m pip install --quiet --upgrade pip
	$(BENCH_VENV)/bin/python -m pip install --quiet $(BENCH_PACKAGES)
	touch $(BENCH_STAMP)

bench: $(STAMP) $(BENCH_STAMP)
	$(BIN)/vtol-companion bench --solver-baselines $(BENCH_VENV)/bin/python

clean:
	rm -rf $(VENV) $(BENCH_VENV) build *.egg-info
