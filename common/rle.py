"""COCO run-length encoding of bool masks, JSON-ready (used by the dataset writer and vision)."""

from __future__ import annotations

import numpy as np


def encode_rle(mask: np.ndarray, columns: tuple[int, int] | None = None) -> dict:
    """COCO compressed RLE of a bool (H, W) mask, with ``counts`` as a str.

    A Fortran-ordered mask is encoded without a copy (pycocotools wants column-major data).
    ``columns=(x0, x1)`` says that the mask is all False outside columns ``x0 <= x < x1`` (the
    caller knows its box): only that band is scanned, and the runs of the zero columns around
    it are added, which gives the same string as the whole mask for a small object in ~1/20
    of the time. A band that is all False falls back to the whole mask.
    """
    from pycocotools import mask as mask_utils

    if columns is not None:
        h, w = mask.shape
        x0, x1 = max(0, int(columns[0])), min(w, int(columns[1]))
        band = np.asfortranarray(mask[:, x0:x1], dtype=bool).ravel(order="F")
        if band.size and band.any():
            # COCO runs alternate 0, 1, 0, ... starting with zeros (a first run of 0 length when
            # the first pixel is set)
            edges = np.flatnonzero(band[1:] != band[:-1]) + 1
            runs = np.diff(np.concatenate(([0], edges, [band.size])))
            if band[0]:
                runs = np.concatenate(([0], runs))
            runs[0] += x0 * h
            tail = (w - x1) * h
            if band[-1]:
                runs = np.concatenate((runs, [tail])) if tail else runs
            else:
                runs[-1] += tail
            rle = mask_utils.frPyObjects({"counts": runs.tolist(), "size": [h, w]}, h, w)
            return {"size": [int(h), int(w)], "counts": rle["counts"].decode("ascii")}
    m = np.asfortranarray(mask, dtype=bool).view(np.uint8)
    rle = mask_utils.encode(m)
    rle["counts"] = rle["counts"].decode("ascii")
    return rle
