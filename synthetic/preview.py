"""Contact sheet of a dataset: one row per frame, RGB | sensor depth | visible masks + boxes."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from common.files import atomic_write_bytes
from common.classes import ALL_CATEGORIES
from common.dataset_format import CLOT_ID, LIQUID_ID, SHAFT_ID

# BGR per global category: peg, pole, tool, skin, burn
_COLOURS = np.array([(0, 200, 255), (255, 160, 0), (80, 255, 80), (200, 170, 150), (255, 0, 200)], dtype=np.uint8)


def _depth_colour(depth_mm: np.ndarray) -> np.ndarray:
    valid = depth_mm > 0
    out = np.zeros((*depth_mm.shape, 3), np.uint8)
    if valid.any():
        lo, hi = np.percentile(depth_mm[valid], [1, 99])
        norm = np.clip((depth_mm.astype(np.float32) - lo) / max(hi - lo, 1.0), 0, 1)
        out = cv2.applyColorMap((255 * (1 - norm)).astype(np.uint8), cv2.COLORMAP_TURBO)
        out[~valid] = 0   # holes are black, as a viewer of RealSense data expects
    return out


def _mask_overlay(bgr: np.ndarray, ids: np.ndarray, objects: list[dict]) -> np.ndarray:
    out = (bgr * 0.45).astype(np.uint8)
    out[ids == LIQUID_ID] = (out[ids == LIQUID_ID] * 0.6 + np.array([40, 40, 120]) * 0.4).astype(np.uint8)
    out[ids == CLOT_ID] = (60, 0, 90)
    out[ids == SHAFT_ID] = (out[ids == SHAFT_ID] * 0.5 + 60).astype(np.uint8)
    cats = {name: i for i, name in enumerate(ALL_CATEGORIES)}
    for o in objects:
        if not o["annotated"]:
            continue
        colour = _COLOURS[cats[o["category"]]]
        m = ids == o["instance_id"]
        out[m] = (0.35 * out[m] + 0.65 * colour).astype(np.uint8)
        x, y, w, h = (int(round(v)) for v in o["bbox"])
        cv2.rectangle(out, (x, y), (x + w - 1, y + h - 1), tuple(int(c) for c in colour), 1)
    return out


def contact_sheet(root: Path, max_frames: int = 6, row_width: int = 960) -> np.ndarray:
    """BGR uint8 image of up to ``max_frames`` frames (lowest frame indices first)."""
    root = Path(root)
    poses = sorted((root / "poses").glob("*/*.json"), key=lambda p: p.stem)[:max_frames]
    rows = []
    for p in poses:
        split, name = p.parent.name, p.stem
        info = json.loads(p.read_text())
        bgr = cv2.imread(str(root / "images" / split / f"{name}.png"), cv2.IMREAD_COLOR)
        depth = cv2.imread(str(root / "depth" / split / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        ids = cv2.imread(str(root / "masks" / split / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        row = np.concatenate([bgr, _depth_colour(depth), _mask_overlay(bgr, ids, info["objects"])], axis=1)
        scale = row_width / row.shape[1]
        row = cv2.resize(row, (row_width, max(1, int(round(row.shape[0] * scale)))), interpolation=cv2.INTER_AREA)
        kind = "blood" if any(o["category"] in ("skin", "burn") for o in info["objects"]) else "turbulence"
        label = f"{split}/{name}  {kind} {info['turbulence']:.2f}"
        cv2.putText(row, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(row)
    if not rows:
        raise FileNotFoundError(f"no frames under {root / 'poses'}")
    return np.concatenate(rows, axis=0)


def write_preview(root: Path, path: Path, max_frames: int = 6) -> None:
    ok, buf = cv2.imencode(".png", contact_sheet(root, max_frames))
    if not ok:
        raise OSError(f"could not encode {path}")
    atomic_write_bytes(path, buf.tobytes())
