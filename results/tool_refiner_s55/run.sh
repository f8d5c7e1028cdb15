#!/usr/bin/env bash
# Fifty-fifth session: the tool tip second stage (README, "Tool tip second stage"). Reruns the
# training, the AP sets and the full-stack checks from the repository root. ~45 min on 2 cores.
set -euo pipefail
R=results/tool_refiner_s55
# training data: the pole refiner's (results/pole_verify_s54/run.sh makes them the same way)
for s in 1010 1011; do
  [ -d out/datasets/peg_refine_s$s ] || asap generate peg --frames 1600 --seed $s \
    --config results/detector_v6_s44/peg_v8_at_grasp.yaml --out out/datasets/peg_refine_s$s --workers 2
done
asap train refiner --class tool --data out/datasets/peg_refine_s1010 out/datasets/peg_refine_s1011 \
  --out runs/tool_refiner_s55 --seed 0 --epochs 8            # the shipped one; its meta then gained nms_iou 0.4
# AP sets: 9816 development, 9817 fresh (9814 and 9812 as the pole sections made them)
for s in 9816 9817; do
  [ -d out/datasets/test_$s ] || asap generate peg --frames 300 --seed $s --turbulence 1 --split test --out out/datasets/test_$s
done
for s in 9816 9817 9814 9812; do
  asap eval detection --data out/datasets/test_$s --refiner vision/weights/pole_refiner.pt --out out/evaldet_${s}_base --json $R/eval_det_${s}_base.json --quiet
  asap eval detection --data out/datasets/test_$s --out out/evaldet_${s}_final --json $R/eval_det_${s}_final.json --quiet
done
# full stack: 9808 development (NMS 0.6 against 0.4), 9813 and 9815 (the pole sections' sequences)
asap eval fp --data out/eval_fp_9808/data/turb_1.00 --out out/eval_fp_9808_tool --quiet
for s in 9813:out/eval_fp_9813_verify 9815:out/eval_fp_9815_v1; do
  asap eval fp --data ${s#*:}/data/turb_1.00 --out out/eval_fp_${s%%:*}_tool --quiet
  asap eval fp --data ${s#*:}/data/turb_1.00 --refiner vision/weights/pole_refiner.pt --out out/eval_fp_${s%%:*}_poleonly --quiet
done
