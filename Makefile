# flexarm: bare-machine workflow (no ROS 2 distribution needed).
#   make setup  - .venv from requirements.txt, CMake path fix, colcon build into install/
#                 (quiet: a line per step with its duration; full output in log/setup-*.log)
#   make test   - ruff + pytest (through env.sh)
#   make run    - the demo
#   make clean  - remove build/ install/ log/ and caches (keeps .venv); make distclean also .venv
# See README.md.

SHELL := /bin/bash
.SHELLFLAGS := -eu -o pipefail -c
.DEFAULT_GOAL := setup
.DELETE_ON_ERROR:

ROOT := $(patsubst %/,%,$(dir $(abspath $(lastword $(MAKEFILE_LIST)))))
PYTHON ?= python3
VENV := $(ROOT)/.venv
VPY := $(VENV)/bin/python
PACKAGES := flexarm_interfaces flexarm_plant flexarm_observer flexarm_bringup

# Stamps live inside the trees they describe, so removing .venv or install/ forces a redo.
VENV_STAMP := $(VENV)/.flexarm-venv.stamp
BUILD_STAMP := $(ROOT)/install/.flexarm-build.stamp
PKG_FILES := $(shell cd $(ROOT) && find $(PACKAGES) -type f -not -path '*/__pycache__/*' 2>/dev/null)

# Every DDS process stays on this machine (see README); values from the caller win.
ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
OPENBLAS_NUM_THREADS ?= 1
export ROS_AUTOMATIC_DISCOVERY_RANGE OPENBLAS_NUM_THREADS

# Extra arguments for pytest, e.g. make test PYTEST_ARGS='-m "not integration" -x'
PYTEST_ARGS ?=

# This machine's pip configuration names local index folders that may not exist; drop that noise.
PIP_NOISE := is ignored: it is neither a file nor a directory

IN_ENV := cd $(ROOT) && source ./env.sh &&

.PHONY: setup venv build test lint run clean distclean

# Set-up is quiet: one line per step with its duration; the full output of every step goes
# to $(SETUP_LOG) (shown, its tail, when a step fails).
SETUP_LOG := $(ROOT)/log/setup-$(shell date +%Y%m%d-%H%M%S).log
SETUP_LOG_SHOWN := $(patsubst $(ROOT)/%,%,$(SETUP_LOG))

# $(call step,WHAT,COMMAND): run COMMAND with its output appended to the log, print WHAT and
# how long it took (or FAILED and the log's last lines).
define step
	@mkdir -p $(dir $(SETUP_LOG)); \
	printf '%s\n' "=== $(1)" >>"$(SETUP_LOG)"; \
	printf '  %-44s' "$(1)"; t0=$$(date +%s%N); \
	if ( $(2) ) >>"$(SETUP_LOG)" 2>&1; then \
	  ms=$$(( ($$(date +%s%N) - t0) / 1000000 )); \
	  printf '%4d.%01d s\n' $$((ms / 1000)) $$((ms % 1000 / 100)); \
	else rc=$$?; echo "FAILED (exit $$rc); the end of $(SETUP_LOG_SHOWN):"; \
	  tail -n 40 "$(SETUP_LOG)"; exit $$rc; fi
endef

setup: $(BUILD_STAMP)
	@echo "flexarm setup: ready (full output: $(SETUP_LOG_SHOWN)); next: source env.sh"

venv: $(VENV_STAMP)

build: $(BUILD_STAMP)

$(VENV_STAMP): $(ROOT)/requirements.txt $(ROOT)/tools/fix_wheel_cmake_paths.py
	@echo "flexarm setup: Python environment .venv (log: $(SETUP_LOG_SHOWN))"
	$(call step,python venv,test -x $(VPY) || $(PYTHON) -m venv $(VENV))
	$(call step,pip install -r requirements.txt,$(VPY) -m pip install --require-virtualenv \
	  -q -r $(ROOT)/requirements.txt 2>&1 | { grep -v "$(PIP_NOISE)" || true; })
	$(call step,repair the wheels' CMake paths,$(VPY) $(ROOT)/tools/fix_wheel_cmake_paths.py $(VENV))
	@touch $(VENV)/COLCON_IGNORE
	@touch $@

# The build sees only the venv as underlay, whatever the calling shell has sourced. The venv is
# no colcon prefix (no local_setup.*): colcon's ament prefix-path extension, which would warn
# about that, is blocked; CMake finds the wheels through CMAKE_PREFIX_PATH / AMENT_PREFIX_PATH.
# Byte-compiling stays on for the build (PYTHONDONTWRITEBYTECODE would make setuptools warn).
$(BUILD_STAMP): $(VENV_STAMP) $(addprefix $(ROOT)/,$(PKG_FILES))
	@echo "flexarm setup: colcon build of $(words $(PACKAGES)) packages into install/ (log: $(SETUP_LOG_SHOWN))"
	$(call step,colcon build,cd $(ROOT) && unset PYTHONPATH COLCON_PREFIX_PATH \
	    PYTHONDONTWRITEBYTECODE && \
	  export VIRTUAL_ENV=$(VENV) PATH=$(VENV)/bin:$$PATH \
	    AMENT_PREFIX_PATH=$(VENV) CMAKE_PREFIX_PATH=$(VENV) \
	    COLCON_EXTENSION_BLOCKLIST=colcon_core.prefix_path.ament && \
	  $(VENV)/bin/colcon --log-base log build \
	    --base-paths $(PACKAGES) \
	    --build-base build --install-base install \
	    --event-handlers console_cohesion+ \
	    --cmake-args -DPython3_EXECUTABLE=$(VPY) -DBUILD_TESTING=OFF)
	@if grep -n -i -E "warning|stderr output" "$(SETUP_LOG)" >/dev/null; then \
	  echo "  warnings in the build (see $(SETUP_LOG_SHOWN)):"; \
	  grep -i -E "warning|stderr output" "$(SETUP_LOG)" | sed 's/^/    /' | head -n 10; fi
	@touch $@

lint: setup
	$(IN_ENV) ruff check .

# ruff, the import contracts (.importlinter) and mypy over the cores (mypy.ini), then pytest even
# if one of those failed (every verdict in one run); fails if any did.
test: setup
	$(IN_ENV) rc=0; ruff check . || rc=$$?; lint-imports --no-cache || rc=$$?; \
	  mypy || rc=$$?; python -m pytest $(PYTEST_ARGS) || rc=$$?; exit $$rc

# --- run: the demo: the Fig 8 arm over DDS in realtime at a stable dt (4 ms), recorded. ---
# Plant and observer are separate processes on a free ROS domain (LOCALHOST discovery); the
# runner shows a live progress line, then prints the summary, the bag and the plot.
run: setup
	mkdir -p $(ROOT)/out
	$(IN_ENV) flexarm run --case fig8 --dt 0.004 --mode realtime --duration 10 --priority 20 \
	  --record out/fig8-realtime-$$(date +%Y%m%d-%H%M%S) --plot out/fig8-realtime.png --force

clean:
	rm -rf $(ROOT)/build $(ROOT)/install $(ROOT)/log $(ROOT)/.pytest_cache $(ROOT)/.ruff_cache
	find $(ROOT) -path $(VENV) -prune -o -name __pycache__ -type d -prune -exec rm -rf {} +

distclean: clean
	rm -rf $(VENV)
