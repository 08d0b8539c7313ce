# Two commands: `make run` (train on SUMO through the ROS 2 stack) and `make test`.
# Both create .venv on first use and install the project with real rclpy from PyPI wheels.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV ?= .venv
PY := $(VENV)/bin/python
ENV ?= sumo
ARGS ?=

# Isolation: never let DDS traffic leave the machine; a random domain per invocation.
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
export ROS_DOMAIN_ID ?= $(shell $(PYTHON) -c "import random; print(random.randint(1, 101))")

.PHONY: install run test bench clean

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[ros,test]'
	touch $@

install: $(VENV)/.installed

run: install
	$(PY) scripts/run_stack.py --env $(ENV) $(ARGS)

test: install
	$(PY) -m pytest -q $(ARGS)

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache
