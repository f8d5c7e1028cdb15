#!/bin/sh
# Detector v10 (forty-eighth session): v9 + 3 epochs on 2400 fresh frames (seed 1009, the same
# look): does the curve still pay? Judged against v9 on the same fresh frames as v9 (9751,
# 9752; no choice was made on them). Run from the root after run.sh.
set -e
A=.venv/bin/asap
export MUJOCO_GL=egl
CFG=results/detector_v6_s44/peg_v8_at_grasp.yaml
[ -f out/datasets/peg_train_s1009/meta.json ] || $A generate peg --frames 2400 --seed 1009 --config $CFG --out out/datasets/peg_train_s1009 --workers 2
[ -f runs/detector_v10_more/train.json ] || $A train detector --data out/datasets/peg_train_s1009 --out runs/detector_v10_more --init results/detector_v9_s48/detector_v9.pt --epochs 3 --imgsz 576 --batch 16 --seed 13 --workers 2 $RESUME
mkdir -p out/cand_v10
cp runs/detector_v10_more/weights/best.pt out/cand_v10/detector.pt
.venv/bin/python -c "import json; d = json.load(open('runs/detector_v10_more/train.json')); d['inference_imgsz'] = 608; json.dump(d, open('out/cand_v10/detector.json', 'w'), indent=2)"
$A eval detection --data out/datasets/test_9751_insulated --weights out/cand_v10/detector.pt --backend onnxruntime --imgsz 608 --out out/eval_det_v10_9751 --quiet
$A eval fp --data out/datasets/fp_9752_insulated --weights out/cand_v10/detector.pt --compare out/cand_v9/detector.pt --out out/eval_fp_9752_v10_vs_v9 --quiet
.venv/bin/python benchmarks/probe_tool_misses.py --data out/datasets/test_9751_insulated --weights out/cand_v10/detector.pt --imgsz 608 --json out/eval_det_v10_9751/tool_misses.json > out/eval_det_v10_9751/tool_misses.txt
echo done
