# ASAP vision: `make demo` sets up a fresh machine and runs the main job on built-in defaults;
# `make test` sets up and runs the test suite. `make setup` skips work already done.
VENV ?= .venv
PY := $(VENV)/bin/python
ASAP := $(VENV)/bin/asap
export MUJOCO_GL ?= egl
DEMO_OUT ?= out/demo

.PHONY: setup test demo bench clean

setup:
	@bash scripts/setup.sh

test: setup
	$(PY) -m pytest tests

demo: setup
	$(ASAP) generate peg --frames 24 --out $(DEMO_OUT)/dataset --seed 0 --workers 2 --preview --overwrite
	@echo "demo: open $(DEMO_OUT)/dataset/preview.png"

bench: setup
	$(PY) benchmarks/bench_generate.py --json bench/generate.json
	$(PY) benchmarks/bench_tracking.py --json bench/tracking.json
	$(PY) benchmarks/bench_vision.py --json bench/vision.json
	$(PY) benchmarks/bench_pose.py --json bench/pose.json

clean:
	rm -rf out bench .pytest_cache
