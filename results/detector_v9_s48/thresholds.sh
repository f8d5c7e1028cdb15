#!/bin/sh
# v9's score thresholds for pegs and poles, chosen on a dev seed (9753: sequences made like
# 9752's, never used to judge) and then judged once on a fresh one (9754). Run from the root
# after run.sh.
set -e
A=.venv/bin/asap
export MUJOCO_GL=egl
TEST=results/detector_v6_s44/test_insulated.yaml
for seed in 9753 9754; do
  [ -f out/datasets/fp_${seed}_insulated/meta.json ] || $A generate peg --frames 60 --sequence --sequences 10 --turbulence 1 --seed $seed --split test --config $TEST --out out/datasets/fp_${seed}_insulated --workers 1
done
mkdir -p out/thr
for t in ${THRESHOLDS:-0.25 0.35 0.45 0.55 0.65}; do
  sed -e "/^peg:/,/^tool:/s/min_score: 0.25 /min_score: $t /" vision/filters.yaml > out/thr/filters_$t.yaml
  $A eval fp --data out/datasets/fp_${SEED:-9753}_insulated --weights out/cand_v9/detector.pt --filters out/thr/filters_$t.yaml --out out/thr/${SEED:-9753}_$t --quiet
done
echo done
