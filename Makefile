# Two commands: `make run` (train the recommended SUMO task through the ROS 2 stack) and `make test`.
# Both create .venv on first use and install the project with real rclpy from PyPI wheels.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV ?= .venv
PY := $(VENV)/bin/python
ENV ?= sumo
ARGS ?=
# ROS=wheels (default): rclpy + Fast DDS from PyPI wheels.
# ROS=system: an apt-installed ROS 2 Jazzy (`source /opt/ros/jazzy/setup.bash` first); the venv
# sees its rclpy through --system-site-packages and the ROS wheels are not installed.
ROS ?= wheels
ifeq ($(ROS),system)
EXTRAS := test
VENV_FLAGS := --system-site-packages
else
EXTRAS := ros,test
VENV_FLAGS :=
endif

# Isolation: never let DDS traffic leave the machine; a random domain per invocation.
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
export ROS_DOMAIN_ID ?= $(shell $(PYTHON) -c "import random; print(random.randint(1, 101))")

.PHONY: install run test test-unit lint typecheck clean

# pip compiles the .pyc files here: keep it (this machine sets PYTHONDONTWRITEBYTECODE=1, so with
# --no-compile every import compiled torch from source again, and the tests took 708 s, not 470).
# A download cut off mid-file (PyPI or a proxy) fails pip at once: each pip call gets three tries,
# and the wheels already fetched stay in pip's cache for the next one.
RETRY = for try in 1 2 3; do $(1) && break; [ $$try = 3 ] && exit 1; \
	echo "install: pip failed (try $$try of 3); trying again in 15 s"; sleep 15; done
$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV_FLAGS) $(VENV)
	$(call RETRY,$(PY) -m pip install --quiet --upgrade pip)
	$(call RETRY,$(PY) -m pip install --quiet -e '.[$(EXTRAS)]')
	touch $@

# The optional AMX kernel of the nearest-neighbour search (cea_ros/core/nn_amx.py). A failed build
# is not an error: the search then uses torch (the build prints why).
NATIVE := cea_ros/core/_native/libnn_amx.so
$(NATIVE): cea_ros/core/_native/nn_amx.c scripts/build_native.py | $(VENV)/.installed
	-$(PY) scripts/build_native.py

install: $(VENV)/.installed $(NATIVE)

# `make run`: the recommended task (the traffic preset) with Rainbow DQN for 12 000 decisions (about
# five minutes here), then the learned controller beside the signal's program and max-pressure on
# unseen demand. ARGS go after these and win (`make run ARGS="--steps 20000 --seed 1"`).
RUN_ARGS ?= $(if $(filter sumo,$(ENV)),--preset traffic --algo rdqn --steps 12000 --checkpoint-every 2000,)
run: install
	$(PY) -m cea_app.train --env $(ENV) $(RUN_ARGS) $(ARGS)

# pytest's own exit code is kept in $(VENV)/.pytest-rc (make itself exits 2 on any failure).
# Two workers (pytest-xdist), each test file on one of them, each worker on its own ROS domain;
# JOBS=0 runs the tests in this process, one after the other.
JOBS ?= 2
test: install
	@$(PY) -m pytest -q $(if $(filter 0,$(JOBS)),,-n $(JOBS) --dist loadfile) $(ARGS); rc=$$?; echo $$rc > $(VENV)/.pytest-rc; exit $$rc

# The pure tier alone (no SUMO process, no ROS): about a minute and a half here.
test-unit: install
	$(PY) -m pytest -q -m unit $(ARGS)

# Lint and format check (ruff, configured in pyproject.toml); `ruff format .` fixes the format.
lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

# Types (mypy, configured in pyproject.toml: the core and the contract near-strict).
typecheck: install
	$(VENV)/bin/mypy

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache
