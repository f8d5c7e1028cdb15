#!/bin/sh
# A/B of the label assignment: the shipped detector fine-tuned 2 epochs on the same 600 fresh
# frames (seed 1006, default config), same seed, tal vs smallest; then tool tips on seed 9750.
set -e
cd /work/main
A=.venv/bin/asap
export MUJOCO_GL=egl
[ -f out/datasets/ab_train_s1006/meta.json ] || $A generate peg --frames 600 --seed 1006 --out out/datasets/ab_train_s1006 --workers 1 --quiet
for rule in tal smallest; do
  [ -f out/ab/run_$rule/train.json ] || $A train detector --data out/datasets/ab_train_s1006 --out out/ab/run_$rule --init vision/weights/detector.pt --epochs 2 --imgsz 576 --batch 16 --seed 11 --workers 1 --assign $rule
  .venv/bin/python benchmarks/probe_tool_misses.py --data out/datasets/single_9750 --weights out/ab/run_$rule/weights/best.pt --imgsz 608 --json out/ab/misses_$rule.json > out/ab/misses_$rule.txt
  .venv/bin/python benchmarks/probe_tool_assignment.py --data out/datasets/single_9750 --weights out/ab/run_$rule/weights/best.pt --assign $rule --json out/ab/assign_$rule.json > out/ab/assign_$rule.txt
done
echo done
