#!/bin/sh
# Pole box refiner (fifty-third session): train the shipped refiner for the shipped detector (v9),
# then the full stack on fresh sequences with it off and on. Run from the repository root.
set -e
A=.venv/bin/asap
export MUJOCO_GL=egl
CFG=results/detector_v6_s44/peg_v8_at_grasp.yaml
[ -f out/datasets/peg_refine_s1010/meta.json ] || $A generate peg --frames 1600 --seed 1010 --config $CFG --out out/datasets/peg_refine_s1010 --workers 2
$A train refiner --data out/datasets/peg_refine_s1010 --out runs/pole_refiner_s53 --seed 0 --epochs 8 --install --quiet
cp runs/pole_refiner_s53/train.json results/pole_refiner_s53/train.json
# development set (the overlap filter's, s51; the refiner's design was chosen on it)
[ -f out/eval_fp_9808/data/turb_1.00/meta.json ] || $A eval fp --turbulence 1 --seed 9808 --sequences 20 --workers 2 --out out/eval_fp_9808 --refiner off --quiet
$A eval fp --data out/eval_fp_9808/data/turb_1.00 --out out/eval_fp_9808_refiner --quiet
# fresh: nothing chosen on it
[ -f out/eval_fp_9811_base/data/turb_1.00/meta.json ] || $A eval fp --turbulence 1 --seed 9811 --sequences 20 --workers 1 --out out/eval_fp_9811_base --refiner off --quiet
$A eval fp --data out/eval_fp_9811_base/data/turb_1.00 --out out/eval_fp_9811_refiner --quiet
for d in eval_fp_9808 eval_fp_9808_refiner eval_fp_9811_base eval_fp_9811_refiner; do
  mkdir -p results/pole_refiner_s53/$d && cp out/$d/report.md out/$d/fp.json results/pole_refiner_s53/$d/
done
# the loop on fresh worlds with the refiner (default)
$A eval loop --delays 0,5 --modes asap --trials 10 --seed 40580 --workers 2 --vision-latency 0.6 --out results/pole_refiner_s53/s40580
