# mm_estimator: `make demo`, `make test`, `make bench`. Each installs what it needs into .venv first.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
# DDS stays on this machine; a domain of our own so parallel runs do not hear each other.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_DOMAIN_ID ?= 42
export PYTHONDONTWRITEBYTECODE := 1
# The estimator's matrices are tiny: threaded BLAS only adds overhead on them.
export OPENBLAS_NUM_THREADS ?= 1

.PHONY: venv tf2-msgs test test-fast lint typecheck demo demo-replay bench bags clean

venv: $(VENV)/.installed

$(VENV)/.installed: requirements.txt setup.py package.xml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps -e .
	$(PY) -m mm_estimator.warmup  # compile the numba kernels once (cache=True keeps them); says so first
	touch $@

# tf2_msgs (TFMessage, for /tf) built from interfaces/tf2_msgs into the venv: PyPI has no wheel of it.
# On a robot it comes with ROS 2; the node without it warns once and publishes no TF (make demo needs none).
TF2_STAMP := $(VENV)/.tf2_msgs
tf2-msgs: $(TF2_STAMP)

$(TF2_STAMP): $(VENV)/.installed requirements-tf2.txt interfaces/tf2_msgs/CMakeLists.txt interfaces/tf2_msgs/package.xml interfaces/tf2_msgs/msg/TFMessage.msg
	$(PY) -m pip install --quiet -r requirements-tf2.txt
	rm -rf build/tf2_msgs && mkdir -p build
	V=$$(cd $(VENV) && pwd); PATH="$$V/bin:$$PATH" AMENT_PREFIX_PATH="$$V" CMAKE_PREFIX_PATH="$$V" \
	  cmake -S interfaces/tf2_msgs -B build/tf2_msgs -DCMAKE_INSTALL_PREFIX="$$V" -DBUILD_TESTING=OFF \
	    -DPython3_EXECUTABLE="$$V/bin/python" -DPython3_FIND_VIRTUALENV=ONLY > build/tf2_msgs.log 2>&1 \
	  && PATH="$$V/bin:$$PATH" cmake --build build/tf2_msgs -j2 >> build/tf2_msgs.log 2>&1 \
	  && cmake --install build/tf2_msgs >> build/tf2_msgs.log 2>&1 \
	  || { tail -30 build/tf2_msgs.log; exit 1; }
	$(PY) -c "from tf2_msgs.msg import TFMessage; TFMessage()"
	touch $@

test: venv tf2-msgs
	$(PY) -m pytest -q test

# The tests that start no DDS participant and no ROS 2 subprocess.
test-fast: venv
	$(PY) -m pytest -q -m "not ros" test

# ruff (lint + format check) and the layer contract (import-linter, contracts in pyproject.toml).
lint: venv
	$(VENV)/bin/ruff check mm_estimator test bench launch
	$(VENV)/bin/ruff format --check mm_estimator test bench launch
	$(VENV)/bin/lint-imports

typecheck: venv
	$(VENV)/bin/mypy

# The live node on the maneuver parameters, the bag played into it, the probabilities as they arrive.
demo: venv
	$(PY) -m mm_estimator.demo.live

demo-replay: venv
	$(PY) -m mm_estimator.demo.replay_demo

bench: venv tf2-msgs
	$(PY) bench/bench_replay.py
	$(PY) bench/bench_node.py
	$(PY) bench/bench_batch.py
	$(PY) bench/bench_memory.py
	$(PY) bench/bench_members.py
	$(PY) bench/bench_rollback.py
	$(PY) bench/bench_multipath.py
	$(PY) bench/bench_nav2.py
	$(PY) bench/bench_smooth.py

# Re-record the bundled bags from the simulator (seed 1).
bags: venv
	for s in damper damper_drift maneuver complexity two_sensors ugv ugv_multipath; do \
	  rm -rf bags/$$s; $(VENV)/bin/mm-estimator simulate $$s --seed 1 --output bags/$$s || exit 1; done

clean:
	rm -rf $(VENV) build install log out .pytest_cache
