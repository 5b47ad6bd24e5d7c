# Dragonfly: every entry point a person or CI needs. `make test` and `make demo` work on a fresh machine with
# Python 3.11: they create the virtual environments and tools they need (pinned in requirements.txt) and run.
SHELL := /bin/bash
.SHELLFLAGS := -o pipefail -c
.DEFAULT_GOAL := help

PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
CORE_VENV := .venv-core
CORE_PY := $(CORE_VENV)/bin/python
TOOLS := .tools
VERSION := $(shell sed -n 's/^version *= *"\(.*\)"/\1/p' blender_manifest.toml)
EXTENSION_ZIP := dist/dragonfly-$(VERSION).zip
BLENDER_EXT = $(PY) $(VENV)/lib/python3.11/site-packages/bpy/5.0/scripts/addons_core/bl_pkg/cli/blender_ext.py
PIP_FLAGS := --disable-pip-version-check --quiet
PIP_QUIET := 2>&1 | { grep -v 'is ignored: it is neither a file nor a directory' || true; }
PACKAGE_SOURCES := $(shell find dragonfly_addon -name '*.py' -not -path '*/__pycache__/*') pyproject.toml
# Checkers the tests call (Khronos glTF-Validator wrapper, assimp) are found on PATH.
export PATH := $(CURDIR)/$(TOOLS)/bin:$(PATH)
export DRAGONFLY_GLTF_VALIDATOR := $(CURDIR)/$(TOOLS)/bin/gltf_validator

.PHONY: help venv core-venv tools test test-core test-blender contracts demo extension bench lint clean

help:
	@echo "make demo       build the demo dragonfly, edit it, write out/demo/{dragonfly.blend,.dfly,.glb,preview.png}"
	@echo "make test       every test: core tests in a venv without bpy, then all tests with bpy"
	@echo "make extension  build and validate $(EXTENSION_ZIP) with Blender's own extension builder"
	@echo "make bench      run every benchmarks/*.py"
	@echo "make lint       ruff and the layer contracts (import-linter, see pyproject.toml)"

# --- environments --------------------------------------------------------------------------------------------
# The full environment: pinned deps including bpy, plus this package in editable mode.
$(VENV)/.stamp: requirements.txt pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install $(PIP_FLAGS) -r requirements.txt $(PIP_QUIET)
	$(PY) -m pip install $(PIP_FLAGS) --no-build-isolation --no-deps -e . $(PIP_QUIET)
	@touch $@

# The core environment: the same pins without bpy and numba (the core tests run the numpy path here, the numba path
# in the full environment), and a regular (non-editable) `pip install .`, so the core
# tests exercise the installed package in a Python where bpy cannot be imported.
$(CORE_VENV)/.stamp: requirements.txt $(PACKAGE_SOURCES)
	@test -x $(CORE_PY) || $(PYTHON) -m venv $(CORE_VENV)
	grep -v -e 'bpy-only' -e 'numba-only' requirements.txt > $(CORE_VENV)/requirements-core.txt
	$(CORE_PY) -m pip install $(PIP_FLAGS) -r $(CORE_VENV)/requirements-core.txt $(PIP_QUIET)
	$(CORE_PY) -m pip install $(PIP_FLAGS) --no-build-isolation --no-deps --force-reinstall . $(PIP_QUIET)
	@rm -rf build
	@touch $@

venv: $(VENV)/.stamp
core-venv: $(CORE_VENV)/.stamp

# Independent checkers: assimp (Debian package; only when missing and apt is usable as root) and the Khronos
# glTF-Validator (npm, project-local). Missing checkers make the tests that need them skip, with a reason.
$(TOOLS)/.stamp: scripts/gltf_validator.cjs
	@if ! command -v assimp >/dev/null; then \
	  if command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ]; then \
	    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq assimp-utils >/dev/null) \
	      || echo "warning: could not install assimp-utils; assimp checks will skip"; \
	  else echo "warning: assimp not found and apt-get unusable; assimp checks will skip"; fi; \
	fi
	@mkdir -p $(TOOLS)/bin
	@if command -v npm >/dev/null; then \
	  npm install --prefix $(TOOLS) --no-audit --no-fund --silent gltf-validator@2.0.0-dev.3.10 \
	    && printf '#!/bin/sh\nNODE_PATH="%s" exec node "%s" "$$@"\n' \
	      "$(CURDIR)/$(TOOLS)/node_modules" "$(CURDIR)/scripts/gltf_validator.cjs" > $(TOOLS)/bin/gltf_validator \
	    && chmod +x $(TOOLS)/bin/gltf_validator; \
	else echo "warning: npm not found; glTF-Validator checks will skip"; fi
	@touch $@

tools: $(TOOLS)/.stamp

# --- the two commands ----------------------------------------------------------------------------------------
PYTEST_ARGS ?=

# Every phase always runs (a core failure still shows what the Blender phase says); any failing fails `make test`.
test:
	@status=0; $(MAKE) --no-print-directory contracts || status=1; \
	  $(MAKE) --no-print-directory test-core || status=1; \
	  $(MAKE) --no-print-directory test-blender || status=1; exit $$status

# The layer contracts: no upward import, no cycle between siblings, a core that knows nothing of Blender. Checked on
# the source tree (not an installed copy), from the repository root.
contracts: $(VENV)/.stamp
	@echo "== layer contracts (import-linter) =="
	$(VENV)/bin/lint-imports --no-cache

test-core: $(CORE_VENV)/.stamp $(TOOLS)/.stamp
	@echo "== core tests, no bpy in this Python (tests needing bpy skip here and run below) =="
	cd tests && ../$(CORE_PY) -m pytest -q -p no:cacheprovider \
	  --rootdir=$(CURDIR) -c $(CURDIR)/pyproject.toml $(PYTEST_ARGS) . \
	  || { status=$$?; [ $$status = 5 ] && echo "(no bpy-free test collected)" || exit $$status; }

test-blender: $(VENV)/.stamp $(TOOLS)/.stamp extension
	@echo "== all tests, with the bpy module =="
	DRAGONFLY_EXTENSION_ZIP=$(CURDIR)/$(EXTENSION_ZIP) $(PY) -m pytest -q $(PYTEST_ARGS)

demo: $(VENV)/.stamp
	$(PY) scripts/demo.py

# --- packaging, benchmarks, lint -----------------------------------------------------------------------------
$(EXTENSION_ZIP): $(VENV)/.stamp blender_manifest.toml __init__.py $(PACKAGE_SOURCES)
	@mkdir -p dist
	$(BLENDER_EXT) build --source-dir . --output-filepath $@
	$(BLENDER_EXT) validate $@

extension: $(EXTENSION_ZIP)

bench: $(VENV)/.stamp
	@set -e; for bench in benchmarks/*.py; do echo "== $$bench =="; $(PY) $$bench; done

lint: $(VENV)/.stamp
	$(PY) -m ruff check .
	$(VENV)/bin/lint-imports --no-cache

clean:
	rm -rf dist build out .pytest_cache .ruff_cache

# --- pictures for the README (rendered headless with Workbench from the shared assets) --------------------------
.PHONY: pictures pictures-editor pictures-retarget
pictures: pictures-editor pictures-retarget
# a range edit on CMU mocap, before and after (scripts/editor_sheet.py)
pictures-editor: $(VENV)/.stamp
	$(PY) scripts/editor_sheet.py --out docs/images/editor_range_edit.png
# a CMU clip retargeted onto CesiumMan, source and target side by side (scripts/retarget_sheet.py)
pictures-retarget: $(VENV)/.stamp
	$(PY) scripts/retarget_sheet.py --png docs/images/retarget.png
