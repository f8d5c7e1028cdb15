"""How much of the tool tips a dataset shows, at pegs and clear of them (annotations only).

For each dataset's split, the tool boxes are split into those overlapping another class's box
in the same image (jaws at a peg or a pole; ``evaluation.fp_rates.touching_other_class``, the FP
sweep's ``recall_by_contact`` definition) and those clear of every other class; prints the
count, the median visible fraction and the median visible area (px) of each group. No detector
runs: it tells whether two test sets ask the same of a detector.

    python benchmarks/probe_tool_visibility.py DIR [DIR ...] [--split test]

(Forty-fourth session: the FP sweep's sequences, seed 9747, touching 624 / median visible 0.54
/ 174 px; single frames at seed 9746, 169 / 0.70 / 240 px.)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from common.boxes import xywh_to_xyxy
from evaluation.fp_rates import touching_other_class

TOOL_CATEGORY_ID = 3            # COCO id of the tool class (class 2 + 1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path, nargs="+", help="datasets written by `asap generate peg`")
    ap.add_argument("--split", default="test")
    args = ap.parse_args(argv)
    for ds in args.data:
        ann_file = ds / "annotations" / f"{args.split}.json"
        if not ann_file.is_file():
            raise SystemExit(f"error: {ann_file} not found: each DIR must be a dataset with a {args.split!r} split")
        by_image: dict[int, list[dict]] = {}
        for a in json.loads(ann_file.read_text())["annotations"]:
            by_image.setdefault(a["image_id"], []).append(a)
        groups: dict[str, list[tuple[float, float]]] = {"touching": [], "clear": []}
        for anns in by_image.values():
            touching = touching_other_class(xywh_to_xyxy([a["bbox"] for a in anns]),
                                            np.array([a["category_id"] for a in anns]))
            for a, t in zip(anns, touching):
                if a["category_id"] == TOOL_CATEGORY_ID:
                    groups["touching" if t else "clear"].append((a["visible_fraction"], a["area"]))
        parts = []
        for name, rows in groups.items():
            r = np.array(rows).reshape(-1, 2)
            med = np.median(r, axis=0) if len(r) else (float("nan"), float("nan"))
            parts.append(f"{name} {len(r)}: visible median {med[0]:.2f}, area median {med[1]:.0f} px")
        print(f"{ds}: " + "; ".join(parts))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
