#!/usr/bin/env bash
# Prove that a refactoring changed structure, not results: run `asap generate`, `asap detect`,
# `asap eval pose`, `asap eval detection` (on two datasets: the COCO merge) and `asap eval fp`
# on fixed seeds at two git revisions and compare every output file byte for byte (timings,
# absolute paths and version stamps left out).
#
#   scripts/same_bytes.sh REV_BEFORE [REV_AFTER]      (REV_AFTER default: the working tree)
#
# Uses this checkout's venv for both; each revision runs from its own `git worktree` through
# PYTHONPATH. ~3-5 minutes per revision on 2 cores. Exit 0 when every file matches.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
PY=${PY:-$ROOT/.venv/bin/python}
before=${1:?usage: scripts/same_bytes.sh REV_BEFORE [REV_AFTER]}
after=${2:-}
work=$(mktemp -d)
trap 'git -C "$ROOT" worktree remove --force "$work/src_a" >/dev/null 2>&1 || true;
      [ -n "$after" ] && git -C "$ROOT" worktree remove --force "$work/src_b" >/dev/null 2>&1 || true;
      rm -rf "$work"' EXIT

run_all() {   # $1 source tree, $2 output folder
    local src=$1 out=$2
    mkdir -p "$out"
    (cd "$src" && export PYTHONPATH="$src" &&
     "$PY" -m pipeline.cli generate peg --frames 6 --seed 123 --size 640x480 --split test --out "$out/ds" --quiet &&
     "$PY" -m pipeline.cli detect --source "$out/ds" --out "$out/det" --quiet --max-overlays 2 > /dev/null &&
     "$PY" -m pipeline.cli eval pose --data "$out/ds" --json "$out/pose.json" > /dev/null &&
     "$PY" -m pipeline.cli generate peg --frames 3 --seed 321 --size 640x480 --split test --out "$out/ds2" --quiet &&
     "$PY" -m pipeline.cli eval detection --data "$out/ds" "$out/ds2" --out "$out/evdet" --json "$out/evdet.json" \
         --quiet > /dev/null &&
     "$PY" -m pipeline.cli eval fp --turbulence 0,1 --sequences 1 --frames 8 --seed 77 --workers 1 \
         --out "$out/fp" --quiet > /dev/null)
}

normalise() {  # drop the fields that legitimately differ between two runs: times, paths, versions
    "$PY" - "$1" <<'EOF'
import json, sys
from pathlib import Path
VOLATILE = {"seconds", "wall_s", "versions", "command", "weights", "detections_json", "created", "plot", "gt", "res"}
def clean(o):
    if isinstance(o, dict):
        return {k: clean(v) for k, v in o.items() if k not in VOLATILE}
    if isinstance(o, list):
        return [clean(v) for v in o]
    if isinstance(o, str) and "/tmp/" in o:
        return "<path>"
    return o
for p in Path(sys.argv[1]).rglob("*.json"):
    p.write_text(json.dumps(clean(json.loads(p.read_text())), sort_keys=True))
for p in Path(sys.argv[1]).rglob("*.md"):
    p.unlink()      # human reports repeat the JSON with timings
EOF
}

git worktree add --detach "$work/src_a" "$before" > /dev/null
src_b=$ROOT
if [ -n "$after" ]; then
    git worktree add --detach "$work/src_b" "$after" > /dev/null
    src_b=$work/src_b
    cp -r "$ROOT/vision/weights/." "$work/src_b/vision/weights/" 2>/dev/null || true
fi
cp -r "$ROOT/vision/weights/." "$work/src_a/vision/weights/" 2>/dev/null || true
echo "same_bytes: $before"
run_all "$work/src_a" "$work/out_a"
echo "same_bytes: ${after:-working tree}"
run_all "$src_b" "$work/out_b"
normalise "$work/out_a"
normalise "$work/out_b"
if diff -r -q "$work/out_a" "$work/out_b"; then
    n=$(find "$work/out_a" -type f | wc -l)
    echo "same_bytes: all $n files identical"
else
    echo "same_bytes: outputs differ (above)"
    exit 1
fi
