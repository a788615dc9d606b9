# Two commands for a fresh machine with Python 3.11 and pip: `make demo` and `make test`.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
OUT    ?= out/demo
# the live view of `make demo`'s network step (docs/web.md); HTTP= turns it off
HTTP   ?= 127.0.0.1:8765

.PHONY: demo demo-install demo-offline demo-network measure test test-slow test-all lint bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --upgrade pip

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/pip install -e .
	touch $@

# MAVProxy (tests/test_mavproxy.py: a real mavproxy.py router and its log tools) without
# its declared GUI dependencies: vtk and opencv are 850 MB that its map and camera modules
# use, and a headless router (--default-modules=) needs only pymavlink, pyserial, numpy.
$(VENV)/.installed-test: pyproject.toml | $(BIN)/python
	$(BIN)/pip install -e '.[test]'
	$(BIN)/pip install --no-deps 'MAVProxy>=1.8.70'
	touch $@ $(VENV)/.installed

# `make demo` = the three steps below, in order. Measured on a fresh clone on this project's
# 2-core machine (`make measure`; figures and conditions in docs/benchmarks.md): 1:44, 2:49
# and 3:50 with other work running (1-minute load 1 to 9); 4:57 was seen on a busier day.
demo:
	@echo "make demo: three steps, about 3 minutes on a fresh 2-core machine (2 to 5 depending on load; the install runs once)"
	@$(MAKE) --no-print-directory demo-install
	@$(MAKE) --no-print-directory demo-offline
	@$(MAKE) --no-print-directory demo-network
	@echo "make demo: done; offline results in $(OUT)/offline, network results in $(OUT)/network"

demo-install:
	@test -f $(VENV)/.installed || echo "[1/3] creating $(VENV) and installing the package and its dependencies (about 1 minute, once)"
	@$(MAKE) --no-print-directory $(VENV)/.installed

demo-offline: $(VENV)/.installed
	@echo "[2/3] offline: flying missions/paper-section4.yaml (150 s) in corrected and paper mode, side by side (10 to 40 s)"
	$(BIN)/python -m gcs compare missions/paper-section4.yaml --out $(OUT)/offline

demo-network: $(VENV)/.installed
	@echo "[3/3] network: six SITL vehicles, link emulator and formation service over loopback UDP, 150 s of mission asked at 3x real time (1 to 3 minutes)"
	$(BIN)/python -m gcs demo --mission missions/paper-section4.yaml --out $(OUT)/network $(if $(HTTP),--http $(HTTP))

# Re-measure every figure README.md quotes (fresh clone, fresh venv, make demo split in steps).
measure:
	python3 benchmarks/measure_readme.py --fresh-clone

# lint-imports: the layer, purity and cycle contracts of pyproject.toml (docs/architecture.md)
# `make test`: ruff, the layer contracts and every test not marked slow (2,165 tests);
# `make test-slow`: the long network flights, MQTT, agents, MAVProxy, browser and daemon
# tests (45 tests). CI (.ci/run) runs both, so every test runs on every change. Both run
# on two pytest-xdist workers per core (`--dist loadgroup` from pyproject: tests sharing a
# module-scoped fixture on one worker): much of the tests' time is daemons and agents
# flying in real time, waiting on the clock, the sockets and the broker, so one worker per
# core left the cores idle (the slow set: 716 s of test time, 387 s of CPU on 2 workers).
# The slow tests go longest first (tests/conftest.py, tests/slow_durations.json;
# --no-loadscope-reorder keeps that order). Measured on this project's 2-core machine
# (docs/benchmarks.md, "The test suite", session 18), quiet: `make test`'s pytest 2:44
# (3:38 on 3 workers, 4:57 on 2 before), `make test-slow`'s 3:48 (5:59 on 2 before); on a
# fresh clone 3:12-3:21 and 3:34-4:24 at load 2-9, 5:54 and 6:01 with both cores pinned.
# PYTEST_WORKERS=N sets the count; PYTEST_WORKERS=0 runs in one process.
# Both first compile every numba kernel into its on-disk cache, one process per core
# (tools/compile_kernels.py; a few seconds when the cache is warm), so that on a fresh
# clone the workers and the daemons the tests start load the kernels instead of each
# compiling them inside a test's time bound.
# PYTHONDONTWRITEBYTECODE is cleared for the tests: where it is set (this machine, many
# container images) every worker compiled and assertion-rewrote the 216 test modules again
# (9.4 CPU s of collection per worker, 3.1 s with the bytecode cached).
PYTEST_WORKERS ?= $(shell echo $$((2 * $$(nproc 2>/dev/null || echo 1))))
test test-slow: export PYTHONDONTWRITEBYTECODE :=
test: $(VENV)/.installed-test
	$(BIN)/ruff check .
	$(BIN)/lint-imports
	$(BIN)/python tools/compile_kernels.py
	$(BIN)/python -m pytest -q -m "not slow" -n $(PYTEST_WORKERS)

test-slow: $(VENV)/.installed-test
	$(BIN)/python tools/compile_kernels.py
	$(BIN)/python -m pytest -q -m slow -n $(PYTEST_WORKERS) --no-loadscope-reorder

test-all: test test-slow

lint: $(VENV)/.installed-test
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/lint-imports

bench: $(VENV)/.installed
	$(BIN)/python benchmarks/bench_offline.py

clean:
	rm -rf $(VENV) out build *.egg-info
