"""Multi-object tracking: SORT with class-aware association and a presence confidence.

numpy in, numpy out; knows nothing of images, renderers or the pipeline.
"""

from tracking.mot import MotFormatError, MotTable, detections_by_frame, read_mot, write_mot
from tracking.sort import TRACK_COLUMNS, Sort, SortConfig, TrackResult, load_config

__all__ = [
    "TRACK_COLUMNS",
    "MotFormatError",
    "MotTable",
    "Sort",
    "SortConfig",
    "TrackResult",
    "detections_by_frame",
    "load_config",
    "read_mot",
    "write_mot",
]
