# softtrack: `make setup` prepares a fresh Debian bookworm machine, `make test` runs every test.
SHELL := /bin/bash
.SHELLFLAGS := -eu -o pipefail -c
ROOT := $(CURDIR)
VENV := $(ROOT)/.venv
PY := $(VENV)/bin/python
WS := $(ROOT)/build/catkin_ws
# Debian's ROS lives under /usr; the workspace overlays it. Every ROS step runs in this environment.
ROSENV := set +u && source $(WS)/devel/setup.bash
CATKIN_ARGS := -DPYTHON_EXECUTABLE=$(PY) -DPython3_EXECUTABLE=$(PY) -DCMAKE_BUILD_TYPE=Release \
               -DCATKIN_ENABLE_TESTING=ON
# Each test run uses its own ROS master port so that it never talks to a user's roscore.
export ROS_MASTER_URI ?= http://localhost:11411

.PHONY: setup debs venv footage setup-footage workspace build test test-python test-ros bench demo clean

setup: debs venv setup-footage workspace

debs:
	tools/install-debian-packages.sh

# The venv is rebuilt only when requirements.txt or setup.py changes.
venv: $(VENV)/.installed
$(VENV)/.installed: requirements.txt setup.py
	test -x $(PY) || /usr/bin/python3 -m venv --system-site-packages $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -r requirements.txt
	$(PY) -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e .
	touch $@

# The real test footage (docs/footage.md): SOFTTRACK_DATA or ../shared/data when complete, else
# fetched (pinned, sha256-checked) into ~/.cache/softtrack/data; SOFTTRACK_DATA_MIRROR names a mirror.
# In `make setup` a failed fetch (offline) is one warning line and the rest of the setup goes on,
# since robot workstations are often offline; `make test` then stops with the same line.
# FOOTAGE_ARGS e.g. "--cache DIR" (test_readme_commands.py: another registry, shared copy and cache).
footage: venv
	$(PY) -m softtrack.footage fetch $(FOOTAGE_ARGS)

setup-footage: venv
	$(PY) -m softtrack.footage fetch --setup

# A catkin workspace in the ignored build/ folder, with this repository linked as src/softtrack
# (entry by entry, see tools/link-package.sh).
workspace: venv
	mkdir -p $(WS)/src
	tools/link-package.sh $(ROOT) $(WS)/src/softtrack
	cd $(WS) && catkin_make $(CATKIN_ARGS) 2>&1 | $(ROOT)/tools/quiet-build.sh

build: workspace

test: test-python test-ros

test-python:
	$(PY) -m softtrack.footage check
	$(PY) -m pytest -q test/python

# catkin_test_results names the failed files; tools/test-failures.py then says why, last, where
# the tail of a CI log shows it. The C++ tests find the footage by SOFTTRACK_DATA: set here to the
# folder the resolver (softtrack.footage) found. The test programs build in parallel; the tests
# then run one at a time (-j1): catkin_make's default -jN -lN started a second rostest whenever the
# load dipped, and the real-time tests (rates, re-finding within a clip) assume the machine's two
# cores are theirs (CI failed twice on two rostests sharing it).
test-ros:
	data=$$($(PY) -m softtrack.footage path) && export SOFTTRACK_DATA="$$data" && \
	  cd $(WS) && $(ROSENV) && catkin_make $(CATKIN_ARGS) tests 2>&1 | $(ROOT)/tools/quiet-build.sh && \
	  catkin_make $(CATKIN_ARGS) run_tests -j1 -l1 2>&1 | $(ROOT)/tools/quiet-build.sh
	cd $(WS) && $(ROSENV) && catkin_test_results build/test_results || { $(ROOT)/tools/test-failures.py build/test_results; exit 1; }

bench:
	$(PY) -m softtrack bench

# Simulator speed: median and p99 time per stereo frame, rendering alone and with PNG writing.
.PHONY: bench-sim
bench-sim:
	$(PY) -m softtrack.sim.bench --scenario exp5 --frames 100

# The benchmark suite (simulate -> track -> evaluate, 5 scenarios x 4 methods); SUITE_ARGS e.g.
# "--frames 300". Writes suite-out/ (ignored) and the combined report docs/results.md.
.PHONY: suite
suite:
	$(PY) -m softtrack suite --out $(ROOT)/suite-out --markdown $(ROOT)/docs/results.md $(SUITE_ARGS)

clean:
	rm -rf build

# Dense stereo cloud: softtrack/DenseCloudNodelet vs stereo_image_proc on the same 1280x720 bag
# (made once from the SurgT pairs); prints Hz and latency (median, p99). See docs/dense_cloud.md.
# On a shared machine: BENCH_CLOUD_ARGS="--autogroup-nice -10".
.PHONY: bench-cloud
bench-cloud:
	test -f $(ROOT)/build/bench/stereo_1280x720.bag || $(PY) tools/make_stereo_bag.py
	$(ROSENV) && $(PY) tools/bench_dense_cloud.py $(BENCH_CLOUD_ARGS)

# The main job: a simulator bag (exp5, made once) through dvrk.launch with rviz (on Xvfb when
# there is no display); leaves the scored constraint topic, an overlay video and a screenshot in demo/.
# DEMO_ARGS e.g. "--scene /tmp/s --frames 40 --out /tmp/d": a short scene (test_readme_commands.py).
demo: workspace
	cd $(WS) && $(ROSENV) && cd $(ROOT) && $(PY) -m softtrack.drivers.replay demo --out $(ROOT)/demo $(DEMO_ARGS)

# End-to-end latency (image arrival -> ActiveConstraint) for the exp5 bag played at 25 Hz.
# BENCH_PIPELINE_ARGS e.g. "--scene /tmp/s --frames 40 --out /tmp/b": a short scene (test_readme_commands.py).
bench-pipeline: workspace
	cd $(WS) && $(ROSENV) && cd $(ROOT) && $(PY) -m softtrack.drivers.replay bench --scene $(ROOT)/demo/exp5 \
	  $(BENCH_PIPELINE_ARGS)

bench-distance:
	$(PY) tools/bench_tool_distance.py

# One hour of simulated video (exp5 in 250 frames, played ping-pong) through dvrk.launch at 50 Hz,
# i.e. 30 min of wall time, with faults injected; prints the summary, writes build/soak/soak.json and
# fails when a soak criterion does (see docs/soak.md). SOAK_ARGS e.g. "--video-minutes 10".
.PHONY: soak
soak: workspace
	cd $(WS) && $(ROSENV) && cd $(ROOT) && $(PY) -m softtrack.drivers.soak --faults \
	  --json $(ROOT)/build/soak/soak.json $(SOAK_ARGS)
