#!/bin/sh
# Detector v9 (forty-eighth session): one long fine-tune of the shipped detector on 3600 fresh
# frames of v8's look (insulated shafts, two tools, jaws at the grasp height), then judged on
# fresh seeds never looked at before (9751: 300 single frames; 9752: 10 x 60 sequence frames),
# against the shipped detector on the same frames. Run from the repository root.
set -e
A=.venv/bin/asap
export MUJOCO_GL=egl
CFG=results/detector_v6_s44/peg_v8_at_grasp.yaml
TEST=results/detector_v6_s44/test_insulated.yaml
[ -f out/datasets/peg_train_s1008/meta.json ] || $A generate peg --frames 3600 --seed 1008 --config $CFG --out out/datasets/peg_train_s1008 --workers 2
[ -f runs/detector_v9_long/train.json ] || $A train detector --data out/datasets/peg_train_s1008 --out runs/detector_v9_long --init vision/weights/detector.pt --epochs 8 --imgsz 576 --batch 16 --seed 12 --workers 2 $RESUME
[ -f out/datasets/test_9751_insulated/meta.json ] || $A generate peg --frames 300 --seed 9751 --turbulence 1 --split test --config $TEST --out out/datasets/test_9751_insulated --workers 1
[ -f out/datasets/fp_9752_insulated/meta.json ] || $A generate peg --frames 60 --sequence --sequences 10 --turbulence 1 --seed 9752 --split test --config $TEST --out out/datasets/fp_9752_insulated --workers 1
# the candidate as installed weights would be: best.pt and its record, predicting at 608
mkdir -p out/cand_v9
cp runs/detector_v9_long/weights/best.pt out/cand_v9/detector.pt
.venv/bin/python -c "import json; d = json.load(open('runs/detector_v9_long/train.json')); d['inference_imgsz'] = 608; json.dump(d, open('out/cand_v9/detector.json', 'w'), indent=2)"
for w in shipped v9; do
  W=vision/weights/detector.pt; [ $w = v9 ] && W=out/cand_v9/detector.pt
  $A eval detection --data out/datasets/test_9751_insulated --weights $W --backend onnxruntime --imgsz 608 --out out/eval_det_${w}_9751 --quiet
done
$A eval fp --data out/datasets/fp_9752_insulated --weights out/cand_v9/detector.pt --compare vision/weights/detector.pt --out out/eval_fp_9752_v9_vs_shipped --quiet
echo done
