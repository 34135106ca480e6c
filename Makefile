# One virtual environment for everything; torch==2.13.0 is the CPU build our machines carry.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
export MUJOCO_GL ?= egl

.PHONY: install vulkan quickstart test test-fast benchmarks tutorials clean

$(BIN)/.installed: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e ".[metaworld,maniskill,adroit,pusht,ray,dev]"
	touch $@

## Mesa 25's lavapipe (a CPU Vulkan driver for SAPIEN / ManiSkill3) into .gl/; nothing system-wide.
.gl/.complete: tools/setup_vulkan.sh
	bash tools/setup_vulkan.sh .gl

vulkan: .gl/.complete

install: $(BIN)/.installed vulkan

## The main job: expert demos -> a small CDP -> evaluation on MetaWorld reach (a few minutes on a CPU).
quickstart: install
	$(BIN)/cdp quickstart --out outputs/quickstart

## The test suite (what CI runs): one pytest-xdist worker a usable core (up to 4), each pinned to its core by
## tests/conftest.py. nproc counts the cores this process may use; xdist's `auto` counts physical cores, which
## is 1 on a 2-vCPU machine whose vCPUs are one core's hyperthreads.
WORKERS ?= $(shell n=$$(nproc); [ $$n -gt 4 ] && n=4; echo $$n)
test: install
	CDP_TUTORIAL_SMALL=1 $(BIN)/python -m pytest -q -n $(WORKERS) --dist worksteal --durations=25 tests src/cdp --doctest-modules --nbmake tutorials

test-fast: install
	$(BIN)/python -m pytest -q tests -m "not slow"

benchmarks: install
	$(BIN)/python benchmarks/kv_cache.py
	$(BIN)/python benchmarks/latency.py
	$(BIN)/python benchmarks/train_throughput.py
	$(BIN)/python benchmarks/collector.py

clean:
	rm -rf $(VENV) outputs .gl
