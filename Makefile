# contactkit — set-up, tests, demo and benchmarks in one place.
#   make demo        create .venv, install everything, run the main job
#   make test        install what the tests need, run the default suite (< 10 min on 2 cores)
#   make test-slow   the slow tests (1 GB MCAP, reduced training runs, '.[serve]' installs on Python 3.10 and 3.12)
#   make bench       the benchmarks; figures go to docs/benchmarks.md
#   make verify-lerobot  load a LeRobot export back with lerobot itself (separate venv, large download)
# Pick another torch build with TORCH, e.g.
#   make test TORCH="torch==2.13.0 --index-url https://download.pytorch.org/whl/cu128"
SHELL := /bin/bash
PYTHON ?= python3.11
VENV ?= .venv
TORCH ?= torch==2.13.0
EXTRAS ?= all
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
STAMP := $(VENV)/.contactkit-$(EXTRAS)-$(shell cat pyproject.toml | sha256sum | cut -c1-12)
DEMO_OUT ?= demo-out

.PHONY: install sysdeps test test-slow bench demo verify-lerobot clean help
.DEFAULT_GOAL := help

help:
	@grep -E '^#   make' Makefile | sed 's/^#   //'

sysdeps:
	@# open3d needs libusb-1.0 at import time.
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  if [ "$$(id -u)" = "0" ] && command -v apt-get >/dev/null; then \
	    echo "installing libusb-1.0-0 (needed by open3d)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null; \
	  else \
	    echo "open3d needs libusb-1.0; run: sudo apt-get install -y libusb-1.0-0" >&2; exit 1; \
	  fi; \
	fi

$(PY):
	@command -v $(PYTHON) >/dev/null || { echo "needs $(PYTHON) (the suite's Python; the package runs on 3.10+, the robot's serve extra is tested on 3.10 and 3.12); set PYTHON=…" >&2; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip

$(STAMP): pyproject.toml | $(PY)
	@# The full install takes about 4 GB (torch, drake, open3d, ray); say so before pip fails half-way.
	@free=$$(df -Pk $(VENV) | awk 'NR==2 {print int($$4/1048576)}'); \
	  if [ "$$free" -lt 5 ]; then \
	    echo "warning: only $${free} GB free where $(VENV) lives; the install needs about 4 GB," \
	         "the tests about 1 GB of temp space" >&2; \
	  fi
	@# Keep a torch that is already there (a CUDA build, say); else take $(TORCH).
	@$(PY) -c 'import torch' 2>/dev/null || $(PIP) install -q --no-cache-dir $(TORCH)
	$(PIP) install -q --no-cache-dir -e '.[$(EXTRAS)]'
	@rm -f $(VENV)/.contactkit-*; touch $@

install: sysdeps $(STAMP)

test: install
	$(PY) -m pytest -q -n auto --dist loadfile --durations=15

test-slow: install
	$(PY) -m pytest -q -m slow

bench: install
	$(PY) -m benchmarks.run

demo: install
	$(PY) -m contactkit.demo --out $(DEMO_OUT)

verify-lerobot: install
	bash scripts/verify_lerobot.sh

clean:
	rm -rf $(DEMO_OUT) bench-out .pytest_cache
