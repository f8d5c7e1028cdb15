#!/bin/sh
# Installing detector v9 (forty-ninth session) as the shipped peg detector, with a segmenter
# trained on its layers and a new int8 twin; then judged on fresh seeds against the previous
# pair (v4 + its segmenter), and the loop run on fresh worlds. Run from the repository root on
# the commit before the install (the previous pair in vision/weights/), with detector v9's run
# (results/detector_v9_s48/run.sh) in runs/detector_v9_long.
set -e
A=.venv/bin/asap
export MUJOCO_GL=egl
D=results/detector_v9_install_s49
CFG=results/detector_v6_s44/peg_v8_at_grasp.yaml
mkdir -p out/prev && cp vision/weights/detector.pt vision/weights/detector.json vision/weights/detector_int8.onnx \
  vision/weights/detector_int8.json vision/weights/segmenter.pt vision/weights/segmenter.json out/prev/
# segmenter on v9's frozen layers: v2's recipe (3 epochs, 2400 images) on v9's training frames
[ -f runs/seg_det_v9/train.json ] || $A train segmenter --data out/datasets/peg_train_s1008 --out runs/seg_det_v9 \
  --detector-weights results/detector_v9_s48/detector_v9.pt --epochs 3 --lr 0.02 --seed 13 --max-images 2400
# install: the detector predicting at 608, its int8 twin on 48 frames of its training recipe, the segmenter
.venv/bin/python -c "from pathlib import Path; from vision.training.detector import install_weights; install_weights(Path('runs/detector_v9_long'), inference_imgsz=608)"
[ -f out/datasets/cal_s1008/meta.json ] || $A generate peg --frames 48 --seed 1008 --split train --config $CFG --out out/datasets/cal_s1008
$A quantize detector --data out/datasets/cal_s1008
.venv/bin/python -c "from pathlib import Path; from vision.training.segmenter import install_segmenter; install_segmenter(Path('runs/seg_det_v9/segmenter.pt'))"
# fresh single frames (seed 9755, today's default look: insulated shafts), both pairs, int8 and float32
[ -f out/datasets/test_9755/meta.json ] || $A generate peg --frames 300 --seed 9755 --turbulence 1 --split test --out out/datasets/test_9755 --workers 1
for b in int8 onnxruntime; do
  $A eval detection --data out/datasets/test_9755 --backend $b --out $D/det_v9_${b}_9755 --quiet
done
$A eval detection --data out/datasets/test_9755 --weights out/prev/detector.pt --backend int8 --out $D/det_v4_int8_9755 --quiet
# masks: each pair's segmenter on its own detector's boxes (the mask head, in bfloat16 here)
$A eval detection --data out/datasets/test_9755 --masks --out $D/masks_v9_9755 --quiet
$A eval detection --data out/datasets/test_9755 --masks --weights out/prev/detector.pt --segmenter out/prev/segmenter.pt --out $D/masks_v4_9755 --quiet
# the loop on fresh worlds, ASAP at 0 and 5 s (results/loop_cells_s49/)
$A eval loop --delays 0,5 --modes asap --trials 20 --seed 40400 --workers 2 --vision-latency 0.6 --out results/loop_cells_s49/s40400
# the full stack on fresh sequences of the default look (seed 9756, 10 x 60 frames at turbulence 1), v9 against v4
$A eval fp --turbulence 1 --seed 9756 --compare out/prev/detector.pt --workers 1 --out out/eval_fp_9756 --quiet
$A eval loop --delays 5 --modes asap --trials 20 --seed 40420 --workers 2 --vision-latency 0.6 --out results/loop_cells_s49/s40420
