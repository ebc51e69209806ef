# Two entry points for a fresh machine: `make demo` and `make test` (both create or reuse .venv).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
STAMP := $(VENV)/.kama-installed
# Debian packages: the test photo (opencv-doc), the CMU mocap clips (assimp-testmodels) and
# Mesa's headless OpenGL (EGL) for the renderer, and Chromium for the three.js check of the GLB files.
DEB_PACKAGES := opencv-doc assimp-testmodels libegl1 libegl-mesa0 libgl1-mesa-dri chromium
MESSI := /usr/share/doc/opencv-doc/examples/data/messi5.jpg

.PHONY: setup system demo sample test bench clean

setup: system $(STAMP)

system:
	@missing=""; for p in $(DEB_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get install -y -q $$missing || { $$SUDO apt-get update -q && $$SUDO apt-get install -y -q $$missing; }; \
	fi

# torch is pinned first so nothing pulls a multi-GB CUDA build.
$(STAMP): pyproject.toml Makefile
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q torch==2.13.0
	$(PIP) install -q -e ".[image,view,ray,dev]" -c constraints.txt
	@touch $(STAMP)

demo: setup
	$(VENV)/bin/kama image $(MESSI) -o out/demo --report
	@echo "look at out/demo/overlay.png (the meshes over the photo), person0_side.png and keypoints.png"

sample: setup
	$(VENV)/bin/kama fit src/kama/data/sample_keypoints.json -o out/sample

test: setup
	$(PY) -m pytest -q

bench: setup
	$(PY) benchmarks/bench_body.py
	$(PY) benchmarks/bench_articulate.py

clean:
	rm -rf $(VENV) out
