#!/bin/sh
# The overlap filter (fifty-first session), judged on fresh sequences (seed 9808, 20 x 60, turbulence 1)
# after its threshold (IoU 0.3) and place (between the shape filter and the tracker) were chosen on
# dev seeds 9753 and 9756. First with pegs and poles exclusive (fp_pegs_and_poles.json), then, after
# a loop trial lost a transfer to it, poles only (the default: poles_only/). Run from the repository root.
set -e
A=.venv/bin/asap
export MUJOCO_GL=egl
$A eval fp --turbulence 1 --seed 9808 --sequences 20 --workers 2 --out out/eval_fp_9808_poles_only --quiet
D=out/eval_fp_9808_poles_only/data/turb_1.00
# pegs exclusive too (the first version)
sed 's/exclusive: false    # (bool) a carried ring/exclusive: true     # (bool) a carried ring/' vision/filters.yaml > out/filters_pegs_and_poles.yaml
$A eval fp --data $D --filters out/filters_pegs_and_poles.yaml --out out/eval_fp_9808_overlap --quiet
# the same frames without the filter: every class `exclusive: false`
sed 's/exclusive: true /exclusive: false/' vision/filters.yaml > out/filters_no_overlap.yaml
$A eval fp --data $D --filters out/filters_no_overlap.yaml --out out/eval_fp_9808_no_overlap --quiet
.venv/bin/python benchmarks/probe_pole_fp.py --data $D --json results/overlap_filter_s51/pole_fp_9808.json
