#!/bin/sh
# Static objects keep their views (VisionConfig.reuse_static_frames) and the FPN around the
# boxes (fifty-second session). Run from the repository root. The loop cells: the same ten
# fresh worlds (40520-40529) at 0 and 5 s with reuse (the default) and, from a checkout of the
# commit before it (8932232, no reuse), without: `git worktree add /tmp/base 8932232`, then
# the second command from /tmp/base with this checkout's .venv (python -m puts /tmp/base's
# packages first). s40520_reuse4 is the first version (any tool near counted; a reused view
# published nothing), kept for its paired +0.41 s.
set -e
A=.venv/bin/asap
export MUJOCO_GL=egl
D=results/static_reuse_s52
.venv/bin/python benchmarks/bench_robot_vision.py --json $D/robot_vision_cropped_fpn.json
$A eval loop --delays 0,5 --modes asap --trials 10 --seed 40520 --workers 2 --vision-latency 0.6 --out $D/s40520_reuse4_moving
# (cd /tmp/base && /work/main/.venv/bin/python -m pipeline.cli.main eval loop --delays 0,5 --modes asap --trials 10 \
#   --seed 40520 --workers 2 --vision-latency 0.6 --out /work/main/$D/s40520_reuse0)
# fresh worlds on the final code (nothing chosen on them)
$A eval loop --delays 0,5 --modes asap --trials 10 --seed 40540 --workers 2 --vision-latency 0.6 --out $D/s40540
$A eval loop --delays 5 --modes asap --trials 20 --seed 40550 --workers 2 --vision-latency 0.6 --out $D/s40550_5s
# after the review's fixes (rings reused only at rest and of the voted shape, ...)
$A eval loop --delays 5 --modes asap --trials 10 --seed 40570 --workers 2 --vision-latency 0.6 --out $D/s40570_5s_review
