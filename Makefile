# Two commands for a fresh machine (Python 3.11, no ROS install needed):
#   make demo   plays the sample bag through depth_node and writes out/demo/
#   make test   runs the test suite
# Both create (or reuse) .venv and install the pinned dependencies into it.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export AMENT_PREFIX_PATH := $(abspath $(VENV)):$(AMENT_PREFIX_PATH)
export PATH := $(abspath $(VENV))/bin:$(PATH)

.PHONY: venv install demo test clean

venv: $(STAMP)

$(STAMP): requirements.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet -r requirements.txt
	touch $@

# Re-installs this package (a second or two) so that the ament index, the executables under
# lib/monopcc_ros and the bundled model in the venv always match the working tree.
install: $(STAMP)
	$(PY) -m pip install --quiet --no-deps --no-build-isolation . 2>&1 | grep -v "is ignored" || true
	rm -rf build monopcc_ros.egg-info

demo: install
	$(PY) -m monopcc_ros.demo --out out/demo

test: install
	$(PY) -m pytest -q -p no:cacheprovider -n 2 --dist loadfile --durations=15 tests

clean:
	rm -rf out build *.egg-info
