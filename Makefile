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

# Most tests wait on wire time, motion and timeouts rather than the CPU: four workers, a file each.
test: install chromium
	$(BIN)/python -m pytest -q -p no:cacheprovider -n 4 --dist loadfile

run: install
	$(BIN)/pantilt demo

bench: install
	$(BIN)/python bench/driver_latency.py
	$(BIN)/python bench/reposition.py
	$(BIN)/python bench/calibration_accuracy.py
	$(BIN)/python bench/api_load.py

clean:
	rm -rf $(VENV) build *.egg-info
