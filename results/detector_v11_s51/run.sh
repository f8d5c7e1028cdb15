#!/bin/sh
# Detector v11 candidate (fifty-first session): is the input size the tool class's lever? The
# shipped detector (v9, trained at 576, predicting at 608) fine-tuned 3 epochs at 768 on 2400
# frames of its own look (seed 1009, the v10 set of the forty-eighth session), judged against
# v9 on fresh seeds: 300 single frames (seed 9810, default config, turbulence 1) and the
# 20 x 60 sequences of seed 9808 (made for the overlap filter; no detector choice was made on
# them). Run from the repository root.
set -e
A=.venv/bin/asap
export MUJOCO_GL=egl
CFG=results/detector_v6_s44/peg_v8_at_grasp.yaml
[ -f out/datasets/peg_train_s1009/meta.json ] || $A generate peg --frames 2400 --seed 1009 --config $CFG --out out/datasets/peg_train_s1009 --workers 2
[ -f runs/detector_v11_768/train.json ] || $A train detector --data out/datasets/peg_train_s1009 --out runs/detector_v11_768 --init vision/weights/detector.pt --epochs 3 --imgsz 768 --batch 16 --seed 14 --workers 2 $RESUME
[ -f out/datasets/test_9810/meta.json ] || $A generate peg --frames 300 --seed 9810 --turbulence 1 --split test --out out/datasets/test_9810 --workers 1
[ -f out/eval_fp_9808_overlap/data/turb_1.00/meta.json ] || $A eval fp --turbulence 1 --seed 9808 --sequences 20 --workers 2 --out out/eval_fp_9808_overlap --quiet
mkdir -p out/cand_v11
cp runs/detector_v11_768/weights/best.pt out/cand_v11/detector.pt
cp runs/detector_v11_768/weights/best.pt results/detector_v11_s51/detector_v11.pt
.venv/bin/python -c "import json; d = json.load(open('runs/detector_v11_768/train.json')); d['inference_imgsz'] = 768; json.dump(d, open('out/cand_v11/detector.json', 'w'), indent=2)"
cp out/cand_v11/detector.json results/detector_v11_s51/detector_v11.json
for run in "v9 vision/weights/detector.pt 608" "v9 vision/weights/detector.pt 768" "v11 out/cand_v11/detector.pt 768" "v11 out/cand_v11/detector.pt 608"; do
  set -- $run
  $A eval detection --data out/datasets/test_9810 --weights $2 --backend onnxruntime --imgsz $3 --out out/eval_det_$1_$3_9810 --quiet
done
$A eval fp --data out/eval_fp_9808_overlap/data/turb_1.00 --weights out/cand_v11/detector.pt --compare vision/weights/detector.pt --out out/eval_fp_9808_v11_vs_v9 --quiet
# v9 predicting at 768 (the same weights, its record's inference_imgsz set to 768): how much is the input alone?
mkdir -p out/cand_v9_768
cp vision/weights/detector.pt out/cand_v9_768/detector.pt
.venv/bin/python -c "import json; d = json.load(open('vision/weights/detector.json')); d['inference_imgsz'] = 768; json.dump(d, open('out/cand_v9_768/detector.json', 'w'), indent=2)"
$A eval fp --data out/eval_fp_9808_overlap/data/turb_1.00 --weights out/cand_v9_768/detector.pt --out out/eval_fp_9808_v9_768 --quiet
# masks from the shipped segmenter (its own backbone pass) in each detector's boxes
$A eval detection --data out/datasets/test_9810 --weights out/cand_v11/detector.pt --backend onnxruntime --imgsz 768 --masks --out out/eval_masks_v11_768_9810 --quiet
$A eval detection --data out/datasets/test_9810 --weights vision/weights/detector.pt --backend onnxruntime --imgsz 608 --masks --out out/eval_masks_v9_608_9810 --quiet
# for installing v11: a segmenter on its layers (the robot runs the mask head on the detector's own maps)
[ -f runs/seg_det_v11/train.json ] || $A train segmenter --data out/datasets/peg_train_s1009 --out runs/seg_det_v11 --detector-weights results/detector_v11_s51/detector_v11.pt --epochs 3 --lr 0.02 --seed 15 --max-images 2400 --quiet
cp runs/seg_det_v11/segmenter.pt results/detector_v11_s51/segmenter_v11.pt
cp runs/seg_det_v11/train.json results/detector_v11_s51/segmenter_v11_train.json
# the v11 pair: its boxes, its segmenter's masks
$A eval detection --data out/datasets/test_9810 --weights out/cand_v11/detector.pt --segmenter runs/seg_det_v11/segmenter.pt --backend onnxruntime --imgsz 768 --masks --out out/eval_masks_v11pair_768_9810 --quiet
echo ALLDONE
