#!/bin/sh
# Pole box verification (fifty-fourth session): retrain the pole refiner with its verification
# logit (the probability that a box lies on an annotated pole, which multiplies the pole's score)
# on the fifty-third session's data, then the full stack and box AP on fresh seeds, the
# fifty-third session's refiner (boxes only) against the new one. Run from the repository root.
set -e
A=.venv/bin/asap
export MUJOCO_GL=egl
CFG=results/detector_v6_s44/peg_v8_at_grasp.yaml
R=results/pole_verify_s54
[ -f out/datasets/peg_refine_s1010/meta.json ] || $A generate peg --frames 1600 --seed 1010 --config $CFG --out out/datasets/peg_refine_s1010 --workers 2
# the boxes-only refiner of s53, for the comparison (the same command as then, no verification)
[ -f runs/pole_refiner_s53/pole_refiner.pt ] || $A train refiner --data out/datasets/peg_refine_s1010 --out runs/pole_refiner_s53 --seed 0 --epochs 8 --no-verify --quiet
# verification on the same 1600 frames (measured on the fresh seeds first; not installed)
$A train refiner --data out/datasets/peg_refine_s1010 --out runs/pole_refiner_s54 --seed 0 --epochs 8 --quiet
cp runs/pole_refiner_s54/train.json $R/train.json
# ... and on 3200 (a second 1600 of the same look): chosen on 9808, installed
[ -f out/datasets/peg_refine_s1011/meta.json ] || $A generate peg --frames 1600 --seed 1011 --config $CFG --out out/datasets/peg_refine_s1011 --workers 2
$A train refiner --data out/datasets/peg_refine_s1010 out/datasets/peg_refine_s1011 --out runs/pole_refiner_s54b --seed 0 --epochs 8 --install --quiet
cp runs/pole_refiner_s54b/train.json $R/train_v2.json
V1=runs/pole_refiner_s54/pole_refiner.pt
S53=runs/pole_refiner_s53/pole_refiner.pt
# development set (s51's; the failures were looked at and the version chosen on it)
[ -f out/eval_fp_9808/data/turb_1.00/meta.json ] || $A eval fp --turbulence 1 --seed 9808 --sequences 20 --workers 2 --out out/eval_fp_9808 --refiner off --quiet
$A eval fp --data out/eval_fp_9808/data/turb_1.00 --refiner $V1 --out out/eval_fp_9808_verify --quiet
$A eval fp --data out/eval_fp_9808/data/turb_1.00 --out out/eval_fp_9808_v2 --quiet
# fresh: nothing chosen on them (the default refiner, then the 1600-frame one, then s53's)
for S in 9813 9815; do
  D=out/eval_fp_${S}_fresh
  [ -f $D/data/turb_1.00/meta.json ] || $A eval fp --turbulence 1 --seed $S --sequences 20 --workers 2 --out $D --refiner off --quiet
  $A eval fp --data $D/data/turb_1.00 --out out/eval_fp_${S}_v2 --quiet
  $A eval fp --data $D/data/turb_1.00 --refiner $V1 --out out/eval_fp_${S}_v1 --quiet
  $A eval fp --data $D/data/turb_1.00 --refiner $S53 --out out/eval_fp_${S}_s53 --quiet
done
[ -f out/datasets/test_9814/meta.json ] || $A generate peg --frames 300 --seed 9814 --turbulence 1 --split test --out out/datasets/test_9814 --workers 2
$A eval detection --data out/datasets/test_9814 --out out/eval_det_9814_v2
$A eval detection --data out/datasets/test_9814 --refiner $V1 --out out/eval_det_9814_verify
$A eval detection --data out/datasets/test_9814 --refiner $S53 --out out/eval_det_9814_s53
for d in eval_fp_9808_verify eval_fp_9808_v2 eval_fp_9813_v1 eval_fp_9813_v2 eval_fp_9813_s53 eval_fp_9815_v1 eval_fp_9815_v2 eval_fp_9815_s53; do
  mkdir -p $R/$d && cp out/$d/report.md out/$d/fp.json $R/$d/
done
for d in eval_det_9814_v2 eval_det_9814_verify eval_det_9814_s53; do mkdir -p $R/$d && cp out/$d/detection.json $R/$d/; done
# the loop on fresh worlds, the robot's vision without the refiner (main) and with it (a worktree
# whose pipeline/robot/assemble.py builds Detector(refiner="auto")), run from each checkout:
#   $A eval loop --delays 0 --modes asap --trials 10 --seed 40590 --workers 2 --vision-latency 0.6 --out $R/loop_40590_refiner_off
#   (worktree) /path/to/main/.venv/bin/python -m pipeline.cli.main eval loop ... --out $R/loop_40590_refiner_on
