# rapid-avatar: `make test` sets everything up from nothing and runs the suite;
# `make demo` shows the system at work. See README.md.

SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
VALIDATOR := tools/gltf-validator
THREEJS := tools/threejs-viewer
COMPRESS := tools/gltf-transform
# Headless OpenGL (Mesa EGL / llvmpipe), libusb for pyusb and Open3D, OpenMP for Open3D,
# Node.js for the Khronos glTF validator and three.js, Xvfb for the window path's test,
# Chromium for the tests that compare three.js's pictures of our files with ours, g++ for
# the meshopt decoder's Python binding (it builds from source).
SYSTEM_PACKAGES := libegl1 libgl1-mesa-dri libegl-mesa0 libusb-1.0-0 libgomp1 nodejs npm xvfb chromium g++
PYTEST_ARGS ?=

.PHONY: test demo roundtrip setup system-packages lint bench clean

test: setup
	$(PY) -m ruff check motions avatars capture runtime avatar_cli tests benchmarks examples
	$(PY) -m pytest -n 2 --dist loadgroup $(PYTEST_ARGS)

demo: setup
	$(PY) examples/product_demo.py --out demo-output

roundtrip: setup
	$(PY) examples/roundtrip_demo.py --out roundtrip-output

bench: setup
	$(PY) benchmarks/bench_library.py

setup: system-packages $(VENV)/.installed $(VALIDATOR)/node_modules/.installed $(THREEJS)/node_modules/.installed \
  $(COMPRESS)/node_modules/.installed

system-packages:
	@bash tools/system-packages.sh $(SYSTEM_PACKAGES)

$(VENV)/.installed: pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(sys.version_info < (3, 11))' || \
	  { echo "rapid-avatar needs Python >= 3.11 (found $$($(PYTHON) --version))"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,dist]'
	touch $@

$(VALIDATOR)/node_modules/.installed: $(VALIDATOR)/package-lock.json
	cd $(VALIDATOR) && npm ci --no-audit --no-fund --loglevel=error
	touch $@

$(THREEJS)/node_modules/.installed: $(THREEJS)/package-lock.json
	cd $(THREEJS) && npm ci --no-audit --no-fund --loglevel=error
	touch $@

$(COMPRESS)/node_modules/.installed: $(COMPRESS)/package-lock.json
	cd $(COMPRESS) && npm ci --no-audit --no-fund --loglevel=error
	touch $@

lint: setup
	$(PY) -m ruff check motions avatars capture runtime avatar_cli tests benchmarks examples

clean:
	rm -rf $(VENV) $(VALIDATOR)/node_modules $(THREEJS)/node_modules $(COMPRESS)/node_modules demo-output roundtrip-output bench-output .pytest_cache
