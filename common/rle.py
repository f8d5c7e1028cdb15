"""COCO run-length encoding of bool masks, JSON-ready (used by the dataset writer and vision)."""

from __future__ import annotations

import numpy as np


def encode_rle(mask: np.ndarray) -> dict:
    """COCO compressed RLE of a bool (H, W) mask, with ``counts`` as a str.

    A Fortran-ordered mask is encoded without a copy (pycocotools wants column-major data).
    """
    from pycocotools import mask as mask_utils

    m = np.asfortranarray(mask, dtype=bool).view(np.uint8)
    rle = mask_utils.encode(m)
    rle["counts"] = rle["counts"].decode("ascii")
    return rle
