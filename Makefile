# Two entry points for a fresh machine: `make demo` and `make test` (both create or reuse .venv).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
STAMP := $(VENV)/.kama-installed

.PHONY: setup demo test bench clean

setup: $(STAMP)

# torch is pinned first so nothing pulls a multi-GB CUDA build; anny goes in without its
# warp-lang dependency (392 MB) because kama skins with its own code (see BENCHMARKS.md).
$(STAMP): pyproject.toml Makefile
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q torch==2.13.0
	$(PIP) install -q --no-deps anny==0.6.2
	$(PIP) install -q -e ".[dev]"
	@touch $(STAMP)

demo: setup
	$(VENV)/bin/kama pose-demo -o out/demo

test: setup
	$(PY) -m pytest -q

bench: setup
	$(PY) benchmarks/bench_body.py

clean:
	rm -rf $(VENV) out
