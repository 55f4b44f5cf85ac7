# piezoworm_ros: two-command setup on a plain machine (Python 3.11, a C compiler, CMake).
#   make demo   set up, then show the package is alive
#   make test   set up, then run the whole test suite (what .ci/run calls)
SHELL := /bin/bash
.SHELLFLAGS := -eo pipefail -c
.DEFAULT_GOAL := demo

PYTHON ?= python3.11
VENV   := $(CURDIR)/.venv
VPY    := $(VENV)/bin/python
PYTEST_ARGS ?=
BACKEND ?= sim

REQ_STAMP   := $(VENV)/.stamp-requirements
BUILD_STAMP := $(CURDIR)/install/.stamp-build

# Everything colcon builds from. A content change is seen through the files'
# mtimes; an added or removed file through the sorted file list, kept in
# $(LIST_STAMP) and rewritten (when make reads this file) only when it differs.
BUILD_SOURCES := $(sort package.xml setup.py setup.cfg resource/piezoworm_ros \
  $(shell find piezoworm_ros piezoworm_interfaces config \
            -name __pycache__ -prune -o -type f ! -name '*.pyc' -print 2>/dev/null))
LIST_STAMP := $(CURDIR)/install/.stamp-sources
ifeq ($(filter clean,$(MAKECMDGOALS)),)
ifneq ($(BUILD_SOURCES),$(strip $(shell cat $(LIST_STAMP) 2>/dev/null)))
$(shell mkdir -p $(dir $(LIST_STAMP)) && echo '$(BUILD_SOURCES)' > $(LIST_STAMP))
endif
endif

# Underlay = the venv prefix (ROS_WHEELS.md fix-up 1); DDS stays on this machine (loopback
# UDP profile unless the shell names its own, as env.sh; docs/network.md).
ROS_ENV := AMENT_PREFIX_PATH=$(VENV) CMAKE_PREFIX_PATH=$(VENV) PATH=$(VENV)/bin:$$PATH \
           FASTRTPS_DEFAULT_PROFILES_FILE=$${FASTRTPS_DEFAULT_PROFILES_FILE:-$(CURDIR)/config/fastdds_loopback.xml} \
           ROS_AUTOMATIC_DISCOVERY_RANGE=$${ROS_AUTOMATIC_DISCOVERY_RANGE:-SYSTEM_DEFAULT}

.PHONY: setup test test-unit test-node test-system demo docs clean

setup: $(BUILD_STAMP)

$(VPY):
	$(PYTHON) -m venv $(VENV)

# Install the pinned wheels only when requirements.txt (or the bluesky extra's
# requirements-bluesky.txt, which the tests need) changed (with uv if it can be had, else
# pip: tools/install_requirements.py), then apply the CMake fix-up
# (ROS_WHEELS.md fix-up 2, idempotent).
$(REQ_STAMP): requirements.txt requirements-bluesky.txt tools/install_requirements.py \
  tools/fix_ros_wheels.py | $(VPY)
	$(VPY) tools/install_requirements.py -r requirements.txt -r requirements-bluesky.txt
	$(VPY) tools/fix_ros_wheels.py $(VENV)
	touch $@

$(LIST_STAMP): ;

# --symlink-install: edits to existing Python files need no rebuild.
# Then numba's cache holds the kernels as imported from both trees (test/support/
# warm_kernels.py): the source tree's compiled while colcon builds, on the core it leaves.
$(BUILD_STAMP): $(REQ_STAMP) $(LIST_STAMP) $(BUILD_SOURCES)
	$(VPY) test/support/warm_kernels.py $(CURDIR) & warm=$$!; \
	$(ROS_ENV) $(VENV)/bin/colcon build --symlink-install \
	  --base-paths . piezoworm_interfaces \
	  --event-handlers console_cohesion- summary+ status- \
	  --cmake-args -DPython3_EXECUTABLE=$(VPY) || { wait $$warm; exit 1; }; \
	wait $$warm
	$(VPY) test/support/warm_kernels.py $(CURDIR)/build/piezoworm_ros
	touch $@

test: setup
	source ./env.sh && tools/run_tests.sh $(PYTEST_ARGS)

# One tier of the suite (pytest markers, test/conftest.py): unit = ROS-free core on
# made-up time; node = nodes in-process; system = installed executables over DDS.
test-unit test-node test-system: test-%: setup
	source ./env.sh && tools/run_tests.sh -m $* $(PYTEST_ARGS)

demo: setup
	source ./env.sh && python tools/demo.py --record demo_out/bag \
	  --backend $(BACKEND)

# docs/parameters.md from the parameter schema (piezoworm_ros/nodes/parameters.py); the unit
# tier checks that it is current.
docs: setup
	source ./env.sh && python tools/gen_parameters_doc.py

clean:
	rm -rf build install log .venv .pytest_cache
	find . -name __pycache__ -type d -prune -exec rm -rf {} +

# x, y and the stage streaming the mm circle for 60 s (BENCH_ARGS='--seconds 600'): control
# rate, late batches, state/samples age at a separate subscriber, CPU of every process.
.PHONY: bench-axis
bench-axis: setup
	source ./env.sh && python tools/bench_axis_nodes.py $(BENCH_ARGS)

# x, y and the stage streaming the mm circle over the emulated I/O device in real time for
# 10 minutes (the device closes the loop; BENCH_ARGS='--seconds 60' for a short run), then
# the stream alone for 30 s (a scripted host, no ROS): its bytes and frames per second.
.PHONY: bench-device
bench-device: setup
	source ./env.sh && python tools/bench_axis_nodes.py --backend device --seconds 600 \
	  $(BENCH_ARGS) && python tools/bench_device_link.py --streaming --seconds 30
