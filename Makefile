PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install deps debs test run bench chromium nginx mosquitto hamlib ffmpeg clean

install: $(STAMP)

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

# Debian's programs the tests drive, installed in one apt run when any is missing (as root; else it says
# what to install): chromium for the dashboard tests (browsers can't be downloaded here); nginx for the
# shipped site (deploy/nginx-pantilt.conf) in tests/deploy, RUNLEVEL=1 so the package starts no system
# nginx on port 80; Mosquitto, whose brokers the MQTT tests start (and `make run` when present); hamlib,
# whose client (rotctl -m 2) drives the rotator door and whose daemon (rotctld -m 1) is the reference for
# its replies (tests/service/test_rotctld.py); ffmpeg, whose ffprobe reads the RTSP door's stream as NVRs
# do (tests/rtsp). The old per-program names stay as aliases.
debs:
	@missing=; \
	command -v chromium >/dev/null 2>&1 || missing="$$missing chromium"; \
	command -v nginx >/dev/null 2>&1 || test -x /usr/sbin/nginx || missing="$$missing nginx"; \
	{ { [ -x /usr/sbin/mosquitto ] || command -v mosquitto >/dev/null 2>&1; } && command -v mosquitto_passwd >/dev/null 2>&1 \
	  && command -v mosquitto_pub >/dev/null 2>&1; } || missing="$$missing mosquitto mosquitto-clients"; \
	{ command -v rotctl >/dev/null 2>&1 && command -v rotctld >/dev/null 2>&1; } || missing="$$missing libhamlib-utils"; \
	command -v ffprobe >/dev/null 2>&1 || missing="$$missing ffmpeg"; \
	if [ -z "$$missing" ]; then exit 0; fi; \
	if [ "$$(id -u)" = 0 ]; then apt-get update -qq && RUNLEVEL=1 DEBIAN_FRONTEND=noninteractive apt-get install -y -qq$$missing >/dev/null; \
	else echo "missing:$$missing: run 'sudo apt-get install -y$$missing'" >&2; fi

chromium nginx mosquitto hamlib ffmpeg: debs

# Two passes: the CPU-bound tests on four workers, then the ones that measure wall-clock time (marked
# `timing` in tests/conftest.py) apart, their modules four at a time (they wait nearly all the time,
# about 0.7 of the two cores), so no timer competes with rendering and solving.
# `make test PASSES=side-by-side` runs the CPU pass beside the timing pass, in a session of its own under
# SCHED_IDLE (`chrt --idle 0`, inherited by its workers and their subprocesses) and the idle I/O class, on
# two workers, back at normal priority once the timing pass ends: about 7.3 min for the two passes instead
# of 9-10 (serial: the CPU pass 230-250 s, the timing pass 310-370 s on this machine), but in three
# fresh-clone runs one to three timing tests missed each time (a limit guard's stopping distance, a
# tracked target's error, an ONVIF Stop under flood), so it is not the default.
PYTEST := $(BIN)/python -m pytest -q -p no:cacheprovider --dist loadfile
# the suite starts Python a few hundred times (workers, `pantilt` commands, services): let them keep the
# project's compiled modules in __pycache__ (an environment that sets PYTHONDONTWRITEBYTECODE, as this
# sandbox's does, had each compile it anew: the CPU pass 251 s against 236 s, 450 CPU-s against 431)
unexport PYTHONDONTWRITEBYTECODE
CPU_WORKERS ?= 2
TIMING_WORKERS ?= 4
# A timing test that misses its wall-clock bound runs once more, and the summary names it (RERUN): on
# two cores shared by four workers, each of five timing passes of 617 tests (2026-12-22) missed one or two
# bounds, a different test every time (each mended, with what it had missed by, in the commit that widened
# or restated it). A test broken for good fails both times. TIMING_RERUNS= runs each once.
TIMING_RERUNS ?= --reruns 1 -rfER
PASSES ?= serial
# the venv and Debian's programs side by side: pip and apt fetch from different registries
deps:
	@$(MAKE) --no-print-directory -j2 install debs

test: deps
ifeq ($(PASSES),serial)
	$(PYTEST) -n 4 -m "not timing"
	$(PYTEST) -n $(TIMING_WORKERS) -m timing $(TIMING_RERUNS)
else
	@log=$$(mktemp); \
	setsid chrt --idle 0 ionice -c 3 $(PYTEST) -n $(CPU_WORKERS) -m "not timing" >"$$log" 2>&1 & cpu=$$!; \
	trap 'kill -- -$$cpu 2>/dev/null; rm -f "$$log"' EXIT; trap 'exit 130' INT TERM; \
	echo "the CPU pass runs beside the timing pass under SCHED_IDLE; its output follows"; \
	$(PYTEST) -n $(TIMING_WORKERS) -m timing $(TIMING_RERUNS); timing=$$?; \
	for p in $$(pgrep -s $$cpu); do chrt -a -o -p 0 $$p 2>/dev/null; ionice -c 2 -p $$p 2>/dev/null; done; \
	wait $$cpu; cpu_rc=$$?; cpu=; cat "$$log"; \
	echo "timing pass exit $$timing, CPU pass exit $$cpu_rc"; \
	[ $$timing -eq 0 ] && [ $$cpu_rc -eq 0 ]
endif

run: install
	$(BIN)/pantilt demo

bench: deps
	$(BIN)/python bench/driver_latency.py
	$(BIN)/python bench/reposition.py
	$(BIN)/python bench/calibration_accuracy.py
	$(BIN)/python bench/triangulation.py
	$(BIN)/python bench/verification.py
	$(BIN)/python bench/onvif_latency.py
	$(BIN)/python bench/api_load.py
	$(BIN)/python bench/video.py
	$(BIN)/python bench/halt_under_load.py
	$(BIN)/python bench/fleet.py

clean:
	rm -rf $(VENV) build *.egg-info
