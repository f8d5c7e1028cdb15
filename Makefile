# ASAP vision: `make demo` sets up a fresh machine and runs the main job on built-in defaults;
# `make test` sets up and runs the test suite. `make setup` skips work already done.
VENV ?= .venv
PY := $(VENV)/bin/python
ASAP := $(VENV)/bin/asap
export MUJOCO_GL ?= egl
DEMO_OUT ?= out/demo

.PHONY: setup test demo bench bench-ray-loop clean

setup:
	@bash scripts/setup.sh

# pytest exits 5 when it collects nothing: that is a failure too, and says so
test: setup
	@$(PY) -m pytest tests; rc=$$?; if [ $$rc -eq 5 ]; then echo "make test: pytest collected no tests" >&2; exit 1; fi; exit $$rc

# The main job on built-in defaults: a small held-out dataset with its preview sheet, the shipped
# detector on it (COCO results + overlays), a short false-positive sweep under turbulence, a
# preview of the burned-skin scene, and one short ASAP trial of the full loop at 1 s delay
# (robot vision in the loop).
demo: setup
	$(ASAP) generate peg --frames 24 --out $(DEMO_OUT)/dataset --seed 7 --split test --workers 2 --preview --overwrite
	$(ASAP) detect --source $(DEMO_OUT)/dataset --out $(DEMO_OUT)/detect --quiet
	$(ASAP) eval fp --turbulence 0,0.5,1 --sequences 1 --frames 30 --out $(DEMO_OUT)/fp --quiet
	$(ASAP) generate skin --frames 6 --out $(DEMO_OUT)/skin --seed 7 --split test --workers 2 --preview --overwrite --quiet
	$(ASAP) detect --source $(DEMO_OUT)/skin --out $(DEMO_OUT)/skin_detect --masks --quiet
	$(ASAP) run loop --mode asap --delay 1 --transfers 2 --seed 7 --out $(DEMO_OUT)/loop --record $(DEMO_OUT)/loop_record --overwrite
	@echo "demo: look at $(DEMO_OUT)/dataset/preview.png, $(DEMO_OUT)/detect/overlays/, $(DEMO_OUT)/fp/report.md,"
	@echo "      the burned-skin scene: $(DEMO_OUT)/skin/preview.png and its detections $(DEMO_OUT)/skin_detect/overlays/,"
	@echo "      and the loop trial: $(DEMO_OUT)/loop/report.md, $(DEMO_OUT)/loop_record/display.mp4 (operator view), remote.mp4"

bench: setup
	$(PY) benchmarks/bench_generate.py --json bench/generate.json
	$(PY) benchmarks/bench_skin.py --json bench/skin.json
	$(PY) benchmarks/profile_generate.py --json bench/profile_generate.json
	$(PY) benchmarks/bench_tracking.py --json bench/tracking.json
	$(PY) benchmarks/bench_vision.py --json bench/vision.json
	$(PY) benchmarks/bench_pose.py --json bench/pose.json
	$(PY) benchmarks/bench_masks.py --json bench/masks.json
	$(PY) benchmarks/bench_robot_vision.py --json bench/robot_vision.json
	$(PY) benchmarks/bench_tool_pivot.py --json bench/tool_pivot.json
	$(ASAP) link bench --fuzz 100000 --json bench/link.json

# 40 short loop trials on local workers and through a local Ray instance: identical records? (~15 min)
bench-ray-loop: setup
	$(PY) benchmarks/bench_ray_loop.py --json bench/ray_loop.json

clean:
	rm -rf out bench .pytest_cache
