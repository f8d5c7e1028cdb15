"""An MP4 file written the safe way: frames go to a temporary name, renamed on close."""

from __future__ import annotations

from pathlib import Path

import numpy as np


class Mp4Writer:
    """OpenCV ``mp4v`` video at ``fps``; sized by the first frame; complete or absent.

    Args:
        path: the final file; until :meth:`close` the frames sit in ``.<name>.partial.mp4`` beside it.
    """

    def __init__(self, path: Path, fps: float) -> None:
        self.path, self.fps, self._w = Path(path), fps, None
        self._tmp = self.path.with_name(f".{self.path.name}.partial.mp4")

    def write(self, bgr: np.ndarray) -> None:
        """Append one (H, W, 3) uint8 BGR frame."""
        import cv2

        if self._w is None:
            h, w = bgr.shape[:2]
            self._w = cv2.VideoWriter(str(self._tmp), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (w, h))
        self._w.write(bgr)

    def close(self) -> None:
        if self._w is not None:
            self._w.release()
            self._w = None
            self._tmp.replace(self.path)
