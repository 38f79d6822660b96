PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install test run bench chromium clean

install: $(STAMP)

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

# Debian's chromium drives the dashboard tests; browsers can't be downloaded here.
chromium:
	@command -v chromium >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; \
	  else echo "chromium missing: run 'sudo apt-get install -y chromium'" >&2; fi; }

# Two passes: the CPU-bound tests on four workers, then the ones that measure wall-clock time
# (marked `timing` in tests/conftest.py) on two, so they don't compete with rendering and solving.
PYTEST := $(BIN)/python -m pytest -q -p no:cacheprovider --dist loadfile
test: install chromium
	$(PYTEST) -n 4 -m "not timing"
	$(PYTEST) -n 2 -m timing

run: install
	$(BIN)/pantilt demo

bench: install
	$(BIN)/python bench/driver_latency.py
	$(BIN)/python bench/reposition.py
	$(BIN)/python bench/calibration_accuracy.py
	$(BIN)/python bench/triangulation.py
	$(BIN)/python bench/api_load.py

clean:
	rm -rf $(VENV) build *.egg-info
