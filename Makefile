# Bootstrap and test targets for vpc_ros (ROS 2 Jazzy from PyPI wheels).
#
# The package is installed editable with pip (PEP 660): pip generates the
# console scripts itself, in .venv/bin, and ignores setup.cfg's
# [develop]/[install] script dirs (those are for colcon / `ros2 run`, which
# look in lib/vpc_ros). So .venv/bin/vpc_run and .venv/bin/vpc_table1 exist,
# and code changes under vpc_ros/ need no reinstall.

PYTHON ?= python3.11
VENV   := .venv
VPY    := $(VENV)/bin/python
STAMP  := $(VENV)/.vpc_ros-installed

# Keep DDS discovery on loopback (no multicast on the LAN interface).
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
# The ROS wheels re-exec python once with LD_LIBRARY_PATH set, guarded by this
# variable; an inherited value would skip that step for our venv.
unexport _ROS_WHEELS_BOOTSTRAP_COMPLETE

.PHONY: venv test demo real-sensors reproduce clean

venv: $(STAMP)

$(STAMP): requirements.txt setup.py setup.cfg package.xml
	@if ! $(VPY) -c 'import sys; assert sys.version_info[:2] == (3, 11)' 2>/dev/null; then \
		echo "creating $(VENV) with $(PYTHON)"; \
		rm -rf $(VENV) && $(PYTHON) -m venv $(VENV); \
	fi
	$(VPY) -m pip install --quiet --upgrade pip
	$(VPY) -m pip install --quiet -r requirements.txt
	$(VPY) -m pip install --quiet --no-deps --no-build-isolation -e .
	@test -x $(VENV)/bin/vpc_run && test -x $(VENV)/bin/vpc_table1
	@touch $@

test: venv
	$(VPY) -m pytest -q test

demo: venv
	$(VENV)/bin/vpc_demo omega07 --out out/demo

real-sensors: venv
	$(VENV)/bin/vpc_demo config/real_sensors.yaml --out out/real_sensors

reproduce: venv
	$(VENV)/bin/vpc_table1 --out docs

clean:
	rm -rf $(VENV) build install log *.egg-info .pytest_cache .hypothesis .ruff_cache
	find . -name __pycache__ -type d -prune -not -path './.git/*' -exec rm -rf {} +
